"""A skill library as one unit: a directory of skill files with a manifest.

``train.py library`` builds the library in a staging directory next to the target
(``.<name>.partial-XXXX``) and, only after every skill, report, table and the manifest is
written, swaps it in place of the target (:func:`staged_library`). An interrupted or failed run
removes the staging directory and leaves the previous library as it was.

``manifest.json``::

    {"format": "tptorch.library", "format_version": 1,
     "skills": {"drop": {"file": "drop.skill", "sha256": "..."}, ...},
     "files": {"drop.json": "<sha256>", "table_fig2.md": "<sha256>", ...},
     "training": {...the settings and configs the skills were trained with...}}

:func:`load_library` checks a directory against its manifest: every listed file present with its
hash, no unlisted ``*.skill`` file, each file holding the skill it is listed under. A directory
without a manifest is still loaded (skills saved one at a time with ``Skill.save`` or
``train.py fit --model.out ...`` have none), but two files holding the same skill name are
refused.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import tempfile
from pathlib import Path
from typing import Iterator, Mapping, Optional, Sequence

from .validation import file_sha256, write_json

__all__ = ["MANIFEST", "load_library", "record_replacement", "staged_library", "write_manifest"]

MANIFEST = "manifest.json"
_FORMAT = "tptorch.library"
_FORMAT_VERSION = 1
#: Files that make up a library directory; a target holding anything else is not replaced.
_LIBRARY_SUFFIXES = (".skill", ".json", ".md")


def _error(msg: str):
    from .skill import SkillFormatError

    return SkillFormatError(msg)


def write_manifest(directory, training: Mapping) -> Path:
    """Write ``directory/manifest.json`` listing every ``*.skill`` (with the skill name it holds)
    and every other file in ``directory`` with its SHA-256, plus the ``training`` settings."""
    from .skill import Skill

    directory = Path(directory)
    skills, files = {}, {}
    for p in sorted(directory.iterdir()):
        if p.name == MANIFEST or p.name.startswith(".") or not p.is_file():
            continue
        if p.suffix == ".skill":
            name = Skill.load(p).name
            if name in skills:
                raise _error(f"{directory}: {skills[name]['file']} and {p.name} both hold skill {name!r}")
            skills[name] = {"file": p.name, "sha256": file_sha256(p)}
        else:
            files[p.name] = file_sha256(p)
    return write_json(directory / MANIFEST, {"format": _FORMAT, "format_version": _FORMAT_VERSION,
                                             "skills": skills, "files": files, "training": dict(training)})


def record_replacement(skill_file, training: Mapping) -> bool:
    """After one skill was re-trained into a library directory (``train.py fit`` with
    ``model.out`` inside a library): list the new file and its report under their new hashes and
    record ``training`` under ``replaced.<skill>`` → True; a directory without a manifest is left
    alone → False. The user chose to replace that skill, so the library stays loadable."""
    from .skill import Skill

    skill_file = Path(skill_file)
    directory = skill_file.parent
    if not (directory / MANIFEST).exists():
        return False
    m = _read_manifest(directory)
    name = Skill.load(skill_file).name
    m["skills"][name] = {"file": skill_file.name, "sha256": file_sha256(skill_file)}
    report = skill_file.with_suffix(".json")
    if report.exists():
        m.setdefault("files", {})[report.name] = file_sha256(report)
    m.setdefault("replaced", {})[name] = json.loads(json.dumps(dict(training), default=str))
    write_json(directory / MANIFEST, m)
    return True


def _read_manifest(directory: Path) -> dict:
    path = directory / MANIFEST
    try:
        m = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise _error(f"{path}: not a readable library manifest ({' '.join(str(exc).split())}); "
                     "re-train the library with `python train.py library`") from None
    if not isinstance(m, dict) or m.get("format") != _FORMAT or not isinstance(m.get("skills"), dict):
        raise _error(f"{path}: not a tptorch library manifest (missing format tag {_FORMAT!r} or 'skills')")
    if m.get("format_version") != _FORMAT_VERSION:
        raise _error(f"{path}: format_version {m.get('format_version')!r} is not supported (expected {_FORMAT_VERSION})")
    for name, entry in m["skills"].items():
        if not isinstance(entry, dict) or not isinstance(entry.get("file"), str) or not isinstance(entry.get("sha256"), str):
            raise _error(f"{path}: skills.{name}: expected {{'file': ..., 'sha256': ...}}, got {entry!r}")
    return m


def load_library(directory, names: Optional[Sequence[str]] = None) -> dict:
    """See :func:`tptorch.skill.load_library`."""
    from .skill import Skill

    directory = Path(directory)
    hint = f"train them first: python train.py library --demos assets/demos --out {directory}"
    if not directory.exists():
        raise FileNotFoundError(f"skill library {directory} does not exist; {hint}")
    if not directory.is_dir():
        raise ValueError(f"{directory}: expected a directory of trained skills (*.skill), got a file")
    if (directory / MANIFEST).exists():
        m = _read_manifest(directory)
        listed = {e["file"] for e in m["skills"].values()}
        stray = sorted(p.name for p in directory.glob("*.skill") if p.name not in listed)
        if stray:
            raise _error(f"{directory}: {', '.join(stray)} not listed in {MANIFEST}; the directory mixes "
                         "library runs. Re-train with `python train.py library` or move the file out")
        wanted = list(m["skills"]) if names is None else list(names)
        unknown = [n for n in wanted if n not in m["skills"]]
        if unknown:
            raise ValueError(f"{directory}: no skill(s) {unknown} in this library; it holds {sorted(m['skills'])}")
        out = {}
        for n in wanted:
            entry = m["skills"][n]
            f = directory / entry["file"]
            if not f.exists():
                raise _error(f"{f}: listed in {directory / MANIFEST} but missing; re-train the library")
            if file_sha256(f) != entry["sha256"]:
                raise _error(f"{f}: content does not match {directory / MANIFEST} (the file was replaced by "
                             "another run or edited); re-train the library with `python train.py library`")
            out[n] = Skill.load(f, expected_name=n)
        return out
    files = sorted(directory.glob("*.skill")) if names is None else [directory / f"{n}.skill" for n in names]
    if not files:
        raise FileNotFoundError(f"no trained skills (*.skill) in {directory}; {hint}")
    out, where = {}, {}
    for f in files:
        s = Skill.load(f, expected_name=None if names is None else f.stem)
        if s.name in out:
            raise _error(f"{directory}: {where[s.name].name} and {f.name} both hold skill {s.name!r}; "
                         "keep one of them")
        out[s.name], where[s.name] = s, f
    return out


def _check_target(target: Path) -> None:
    if not target.exists():
        return
    if not target.is_dir():
        raise ValueError(f"--out: {target} exists and is not a directory")
    foreign = sorted(p.name for p in target.iterdir()
                     if not (p.name.startswith(".") or (p.is_file() and p.suffix in _LIBRARY_SUFFIXES)))
    if foreign:
        raise ValueError(f"--out: {target} holds {foreign[0]!r}, which is not part of a skill library; the "
                         "library replaces the whole directory, so choose another --out or move it away")


@contextlib.contextmanager
def staged_library(target) -> Iterator[Path]:
    """A staging directory for a new library at ``target``: yields its path; on normal exit the
    staging directory replaces ``target`` (the previous content is removed only after the new
    one is in place), on any exception (Ctrl-C included) it is deleted and ``target`` is
    untouched."""
    target = Path(target)
    _check_target(target)
    target.parent.mkdir(parents=True, exist_ok=True)
    stage = Path(tempfile.mkdtemp(prefix=f".{target.name}.partial-", dir=target.parent))
    old = None
    try:
        yield stage
        os.chmod(stage, 0o755)
        if target.exists():
            old = Path(tempfile.mkdtemp(prefix=f".{target.name}.old-", dir=target.parent))
            os.replace(target, old / target.name)
        os.replace(stage, target)
    except BaseException:
        # Interrupted between the two renames: put the previous library back.
        if old is not None and (old / target.name).exists() and not target.exists():
            os.replace(old / target.name, target)
        shutil.rmtree(stage, ignore_errors=True)
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
        raise
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)
