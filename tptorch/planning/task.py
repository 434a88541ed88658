"""Task definitions: a requested skill sequence, the paper's alternatives, transition macros.

A task file (YAML)::

    name: task2
    sequence: [grasp_side, insert]                      # a, the requested sequence
    alternatives:                                       # a', fixed alternatives (optional)
      - [grasp_top, translate, grasp_side, insert]
    transitions:                                        # macros the insertion search tries
      - [grasp_top, translate]                          # at every position of `sequence`
    decision: {c_min: -10.0, alpha: 10.0}               # the relative-improvement rule
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Mapping, Sequence

from ..validation import finite_number, read_yaml


def _names(value, field_name: str) -> tuple[str, ...]:
    if isinstance(value, str) or not isinstance(value, (list, tuple)) or not value:
        raise ValueError(f"{field_name}: expected a non-empty list of skill names, got {value!r}")
    for v in value:
        if not isinstance(v, str) or not v:
            raise ValueError(f"{field_name}: expected skill names (strings), got {v!r}")
    return tuple(value)


@dataclass(frozen=True)
class Task:
    name: str
    sequence: tuple[str, ...]
    alternatives: tuple[tuple[str, ...], ...] = ()
    transitions: tuple[tuple[str, ...], ...] = ()
    c_min: float = -10.0
    alpha: float = 10.0

    @classmethod
    def from_dict(cls, d: Mapping, *, source: str = "task") -> "Task":
        if not isinstance(d, Mapping):
            raise ValueError(f"{source}: expected a mapping with 'name' and 'sequence', got {type(d).__name__}")
        known = {"name", "sequence", "alternatives", "transitions", "decision", "description"}
        unknown = sorted(set(d) - known)
        if unknown:
            raise ValueError(f"{source}: unknown key(s) {unknown}; allowed: {sorted(known)}")
        if "sequence" not in d:
            raise ValueError(f"{source}: missing 'sequence' (the requested list of skills)")
        decision = d.get("decision") or {}
        if not isinstance(decision, Mapping):
            raise ValueError(f"{source}: decision: expected a mapping {{c_min: ..., alpha: ...}}, got {decision!r}")
        bad = sorted(set(decision) - {"c_min", "alpha"})
        if bad:
            raise ValueError(f"{source}.decision: unknown key(s) {bad}; allowed: c_min, alpha")
        alpha = finite_number(decision.get("alpha", 10.0), f"{source}: decision.alpha", positive=True)
        c_min = finite_number(decision.get("c_min", -10.0), f"{source}: decision.c_min")
        for key in ("alternatives", "transitions"):
            if not isinstance(d.get(key) or [], (list, tuple)):
                raise ValueError(f"{source}: {key}: expected a list of skill sequences, got {d.get(key)!r}")
        return cls(
            name=str(d.get("name", source)),
            sequence=_names(d["sequence"], f"{source}.sequence"),
            alternatives=tuple(_names(a, f"{source}.alternatives[{i}]") for i, a in enumerate(d.get("alternatives") or [])),
            transitions=tuple(_names(a, f"{source}.transitions[{i}]") for i, a in enumerate(d.get("transitions") or [])),
            c_min=c_min,
            alpha=alpha,
        )

    def skill_names(self) -> set[str]:
        names = set(self.sequence)
        for seq in (*self.alternatives, *self.transitions):
            names.update(seq)
        return names

    def check_skills(self, available: Sequence[str]) -> None:
        missing = sorted(self.skill_names() - set(available))
        if missing:
            raise ValueError(f"task {self.name!r}: unknown skill(s) {missing}; trained skills are {sorted(available)}")


def load_task(path) -> Task:
    """A task from a YAML file; errors (missing file, a directory, binary or invalid YAML, a
    non-finite or non-numeric number, an unknown key) are one line naming the file and the key."""
    d = read_yaml(path, "task file")
    return Task.from_dict(d, source=str(path))
