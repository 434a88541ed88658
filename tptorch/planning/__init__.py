"""Planning with learned skills: sequence confidence, free-parameter optimisation, decisions.

- :mod:`.sequence` — eq. (7)–(8): predicted intermediate states and the soft-minimum confidence.
- :mod:`.free_parameters` — free task parameters (e.g. translate's destination ``d``) as
  ``(x, y, z, yaw)`` vectors and their poses.
- :mod:`.optimize` — eq. (9): the paper's Nelder–Mead baseline and our batched multi-start
  gradient method, behind one interface.
- :mod:`.decision` — the relative-improvement rule and the search over where to insert a
  transition.
- :mod:`.task` — task definitions (sequence, alternatives, transitions) and their YAML files.
"""

from .decision import Decision, DecisionRule, PlanCandidate, plan_task, relative_improvement
from .free_parameters import FreeSlot, pose_from_vector, vector_from_pose
from .optimize import OptimizationResult, optimize_free_parameters
from .sequence import SequenceEvaluation, evaluate_sequence, soft_minimum
from .task import Task, load_task

__all__ = [
    "Decision", "DecisionRule", "PlanCandidate", "plan_task", "relative_improvement", "FreeSlot",
    "pose_from_vector", "vector_from_pose", "OptimizationResult", "optimize_free_parameters",
    "SequenceEvaluation", "evaluate_sequence", "soft_minimum", "Task", "load_task",
]
