"""tptorch: task-parameterized skill models on Riemannian manifolds and skill-sequence planning.

The user-facing names, ``import tptorch as tp``:

- demonstrations: :class:`Demonstration`, :func:`load_demonstrations` / :func:`save_demonstrations`
  (``.npz``), :func:`from_arrays` (explicit ``quat_order``), :func:`read_csv`;
- skills: :class:`SkillSpec`, :class:`Skill` (``Skill.fit(spec, demos)``, ``skill.confidence(...)``),
  :func:`load_library`;
- tasks and planning: :class:`Task`, :func:`load_task`, :func:`plan`, :func:`evaluate_sequence`;
- scenes: :func:`scene` (a scene file's planning state), :func:`load_scene`, :func:`check_scene`.

States may be numpy arrays, lists or tensors of any float dtype, unbatched or batched; batch
shapes broadcast and results come back in the caller's batch shape. Quaternions are w-x-y-z.
Names load on first use (``import tptorch`` itself is cheap and imports neither PyBullet nor
Lightning).
"""

__version__ = "0.1.0"

_NAMES = {
    "Demonstration": ("tptorch.data", "Demonstration"),
    "DemonstrationFormatError": ("tptorch.data", "DemonstrationFormatError"),
    "load_demonstrations": ("tptorch.data", "load"),
    "save_demonstrations": ("tptorch.data", "save"),
    "load_demonstration_library": ("tptorch.data", "load_library"),
    "from_arrays": ("tptorch.data", "from_arrays"),
    "read_csv": ("tptorch.data.convert", "read_csv"),
    "SkillSpec": ("tptorch.skill", "SkillSpec"),
    "Skill": ("tptorch.skill", "Skill"),
    "SkillFormatError": ("tptorch.skill", "SkillFormatError"),
    "load_library": ("tptorch.skill", "load_library"),
    "Task": ("tptorch.planning", "Task"),
    "load_task": ("tptorch.planning", "load_task"),
    "Decision": ("tptorch.planning", "Decision"),
    "plan": ("tptorch.api", "plan"),
    "evaluate_sequence": ("tptorch.api", "evaluate_sequence"),
    "scene": ("tptorch.api", "scene"),
    "load_scene": ("tptorch.experiments.scenes", "load_config"),
    "check_scene": ("tptorch.experiments.scenes", "check_scene"),
    "planning_scene": ("tptorch.experiments.scenes", "planning_scene"),
}

__all__ = sorted(_NAMES)


def __getattr__(name):
    if name in _NAMES:
        import importlib

        module, attr = _NAMES[name]
        value = getattr(importlib.import_module(module), attr)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'tptorch' has no attribute {name!r}")


def __dir__():
    return sorted(list(globals()) + list(_NAMES))
