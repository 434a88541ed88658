"""A skill: its spec (objects, free parameters, frames), trajectory model (TP-HSMM) and conditions.

Batched and differentiable evaluation in new scenes (docs/design.md, "Equations"):

- :meth:`Skill.frames` builds the task parameters TP_a from a scene: an object's or free
  parameter's frame is its pose; ``r`` is the robot's end-effector pose (position + orientation of
  ``robot``) at the skill start.
- :meth:`Skill.world_components` maps every component's frame-local Gaussians to the world and
  multiplies them over the frames → a Gaussian batch (B, K) on R^3 × S^3 × R.
- :meth:`Skill.confidence` is the paper's eq. (5):
  c_a = log Σ_k π_k N(ξ | μ̂_k, Σ̂_k) + Σ_{o ∈ O_a ∪ F_a} log N(p_o | μ̂_1,o, Σ̂_1,o), ξ the robot
  state at the skill start. ``trajectory_weights="priors"`` (default, as the paper writes) uses
  the mixture priors π_k; ``"initial"`` uses the HSMM's initial-state distribution instead (for a
  left-to-right model: the first component only, i.e. "does the robot stand where this skill
  starts"). A target whose precondition has no frame (TP_a = {o}) contributes nothing.
- :meth:`Skill.predict` is eq. (6), with one change: the robot's final state is predicted like an
  object's, by the product over TP_a of task-parameterized Gaussians of the demonstrations' final
  robot poses (the paper takes the mean of the last component's world Gaussian, which averages
  the whole final motion segment; set ``ROBOT_PREDICTION = "last_component"`` for that),
  o ∈ O_a final = mean of its effect product, other objects unchanged.

Everything takes ``product_iterations``: None iterates every Gaussian product to convergence; an
int runs that many iterations (deterministic cost, differentiable with autograd).

Files: :meth:`Skill.save` writes ``{format, format_version, spec, n_components, state_dict}`` with
``torch.save`` to a temporary file renamed into place (atomic); :meth:`Skill.load` reads it with
``weights_only=True`` and raises :class:`SkillFormatError` (a ``ValueError``) naming the file and
what is wrong for a corrupt, foreign or mismatched file.
"""

from __future__ import annotations

import itertools
import math
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Mapping, Optional, Sequence

import torch
from torch import Tensor

from ._boundary import restore, scene_inputs
from .data import Demonstration, DemonstrationFormatError, validate_set
from .validation import atomic_write, check_skill_state
from .frames import Frame, mapped_product
from .gaussian import Gaussian
from .manifolds import POSE, ROBOT
from .models.conditions import (
    CONDITION_REGULARIZATION,
    MIN_DEMONSTRATIONS,
    ConditionRegularization,
    EffectModel,
    PreconditionModel,
)
from .models.tp_gmm import RidgeLike
from .models.tp_hsmm import DEFAULT_SUBSAMPLE, TPHSMM

__all__ = [
    "ConfidenceTerms",
    "DEFAULT_CANDIDATES",
    "FORMAT_VERSION",
    "ROBOT_FRAME",
    "Skill",
    "SkillFormatError",
    "SkillSpec",
    "choose_frames",
    "demo_frame_poses",
    "demo_sequences",
]

FORMAT_VERSION = 3
_FORMAT = "tptorch.skill"
#: Name of the frame at the robot's initial end-effector pose.
ROBOT_FRAME = "r"
#: Target name of the robot's final pose in the effect model.
ROBOT_EFFECT = "robot"
#: How eq. (6) predicts the robot's final state: "effect" (default; a task-parameterized Gaussian
#: of the demonstrations' final poses, like the objects' effects) or "last_component" (the
#: paper: the mean of the last HSMM component, i.e. the average of the final motion segment,
#: which sits centimetres short of where the skill actually ends).
ROBOT_PREDICTION = "effect"
#: Default candidate numbers of components for model selection.
DEFAULT_CANDIDATES = tuple(range(3, 9))


class SkillFormatError(ValueError):
    """A skill file is corrupt, not a skill file, or does not match the expected format."""


@dataclass(frozen=True)
class SkillSpec:
    """What a skill acts on: ``objects`` O_a, ``free_parameters`` F_a and its frames TP_a ⊆
    O_a ∪ F_a ∪ {"r"} (names, in a fixed order)."""

    name: str
    objects: tuple[str, ...]
    free_parameters: tuple[str, ...] = ()
    frames: tuple[str, ...] = ()

    def __post_init__(self):
        if not isinstance(self.name, str) or not self.name:
            raise ValueError(f"name: expected a non-empty skill name, got {self.name!r}")
        for fld in ("objects", "free_parameters", "frames"):
            v = getattr(self, fld)
            if isinstance(v, str) or not all(isinstance(s, str) and s for s in v):
                raise ValueError(f"{fld}: expected a list of non-empty names, got {v!r}")
            object.__setattr__(self, fld, tuple(v))
            if len(set(v)) != len(v):
                raise ValueError(f"{fld}: names must be unique, got {list(v)}")
        if ROBOT_FRAME in self.objects or ROBOT_FRAME in self.free_parameters:
            raise ValueError(f"objects/free_parameters: {ROBOT_FRAME!r} is reserved for the robot frame; rename it")
        clash = set(self.objects) & set(self.free_parameters)
        if clash:
            raise ValueError(f"free_parameters: {sorted(clash)} also listed as objects; a name is one or the other")
        if not self.frames:
            raise ValueError(f"frames: skill {self.name!r} needs at least one frame (choose from {self.frame_choices})")
        unknown = [f for f in self.frames if f not in self.frame_choices]
        if unknown:
            raise ValueError(
                f"frames: skill {self.name!r} names unknown frame(s) {unknown}; frames must be among the "
                f"skill's objects, free parameters or {ROBOT_FRAME!r}: {list(self.frame_choices)}"
            )

    @property
    def frame_choices(self) -> tuple[str, ...]:
        return (*self.objects, *self.free_parameters, ROBOT_FRAME)

    @property
    def targets(self) -> tuple[str, ...]:
        """Precondition targets O_a ∪ F_a."""
        return (*self.objects, *self.free_parameters)

    def replace_frames(self, frames: Sequence[str]) -> "SkillSpec":
        return SkillSpec(self.name, self.objects, self.free_parameters, tuple(frames))

    def to_dict(self) -> dict:
        return {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(self).items()}

    @classmethod
    def from_config(cls, path) -> "SkillSpec":
        """The spec in a skill config's ``data`` section (``configs/skills/<name>.yaml``): its
        ``skill``, ``objects``, ``free_parameters`` and ``frames`` (a list, or ``all``)."""
        import yaml

        path = Path(path)
        if not path.exists():
            raise FileNotFoundError(f"skill config {path} does not exist")
        d = (yaml.safe_load(path.read_text()) or {}).get("data") or {}
        if "skill" not in d or "objects" not in d:
            raise ValueError(f"{path}: data.skill and data.objects are required")
        objects, free = tuple(d["objects"]), tuple(d.get("free_parameters") or ())
        frames = d.get("frames", "all")
        if frames == "all":
            frames = (*objects, *free, ROBOT_FRAME)
        elif isinstance(frames, str):
            raise ValueError(f"{path}: data.frames = {frames!r} needs training to decide; "
                             "use `python train.py library` or give the frames as a list")
        return cls(d["skill"], objects, free, tuple(frames))

    @classmethod
    def from_dict(cls, d: Mapping) -> "SkillSpec":
        return cls(d["name"], tuple(d["objects"]), tuple(d.get("free_parameters", ())), tuple(d["frames"]))


@dataclass
class ConfidenceTerms:
    """Eq. (5) and its parts, each ``(B,)``: ``total = trajectory_term + Σ precondition_terms``."""

    total: Tensor
    trajectory_term: Tensor
    precondition_terms: dict[str, Tensor] = field(default_factory=dict)


# ---------------------------------------------------------------------------------------------
# demonstrations → training data
# ---------------------------------------------------------------------------------------------


def _check_demos(spec: SkillSpec, demos: Sequence[Demonstration]) -> list[Demonstration]:
    if isinstance(demos, Demonstration) or not isinstance(demos, (list, tuple)):
        raise TypeError(f"demos: expected a list of tptorch.data.Demonstration, got {type(demos).__name__}")
    demos = list(demos)
    if len(demos) < MIN_DEMONSTRATIONS:
        raise ValueError(f"demos: skill {spec.name!r} has {len(demos)} demonstrations; at least "
                         f"{MIN_DEMONSTRATIONS} are needed to fit its conditions (record more)")
    for i, d in enumerate(demos):
        if not isinstance(d, Demonstration):
            raise TypeError(f"demos[{i}]: expected a Demonstration, got {type(d).__name__}")
    try:
        validate_set(demos)
    except DemonstrationFormatError as exc:
        raise ValueError(str(exc)) from None
    d0 = demos[0]
    missing = [o for o in spec.objects if o not in d0.objects]
    if missing:
        raise ValueError(f"demos[*].objects: skill {spec.name!r} needs objects {missing}, the demonstrations "
                         f"record {sorted(d0.objects)}; fix the skill's objects or re-record")
    missing = [f for f in spec.free_parameters if f not in d0.free_parameters]
    if missing:
        raise ValueError(f"demos[*].free_parameters: skill {spec.name!r} needs {missing}, the demonstrations "
                         f"have {sorted(d0.free_parameters)}")
    return demos


def demo_frame_poses(spec: SkillSpec, demos: Sequence[Demonstration], names: Optional[Sequence[str]] = None) -> dict[str, Tensor]:
    """Initial pose of every frame (or target) name of each demonstration → {name: (M, 7)}."""
    names = spec.frame_choices if names is None else names
    out = {}
    for n in names:
        if n == ROBOT_FRAME:
            out[n] = torch.stack([d.robot[0, :7] for d in demos])
        elif n in spec.free_parameters:
            out[n] = torch.stack([d.free_parameters[n] for d in demos])
        else:
            out[n] = torch.stack([d.objects[n][0] for d in demos])
    return out


def demo_sequences(spec: SkillSpec, demos: Sequence[Demonstration]) -> list[Tensor]:
    """Each demonstration's robot trajectory seen from every frame of ``spec``: list of (T_m, P, 8)."""
    poses = demo_frame_poses(spec, demos, spec.frames)
    P = torch.stack([poses[f] for f in spec.frames], 1)  # (M, P, 7)
    out = []
    for m, d in enumerate(demos):
        frame = Frame.from_pose(P[m], validate=False)  # batch (P,)
        out.append(frame.apply_inverse(d.robot[:, None, :]))  # (T, P, 8)
    return out


# ---------------------------------------------------------------------------------------------
# the skill
# ---------------------------------------------------------------------------------------------


class Skill(torch.nn.Module):
    """A learned skill (buffers only). Build with :meth:`fit` or :meth:`load`.

    ``dtype`` is that of the mixture, condition and effect models (``fit`` takes the
    demonstrations' dtype); the HSMM dynamics (transitions, durations) are float64 whatever it is."""

    def __init__(self, spec: SkillSpec, n_components: int, *, dtype=torch.float64):
        super().__init__()
        if not isinstance(spec, SkillSpec):
            raise TypeError(f"spec: expected a SkillSpec, got {type(spec).__name__}")
        self.spec = spec
        self.trajectory = TPHSMM(ROBOT, n_components, len(spec.frames), dtype=dtype)
        self.precondition = PreconditionModel(spec.targets, spec.frames, dtype=dtype)
        self.effect = EffectModel(spec.objects, spec.frames, dtype=dtype)
        # The robot's own effect: its final pose (R^3 × S^3) in every frame, as for objects, and the
        # demonstrations' mean final gripper opening (frames do not act on it).
        self.robot_effect = EffectModel((ROBOT_EFFECT,), spec.frames, dtype=dtype)
        self.register_buffer("final_gripper", torch.zeros(1, dtype=dtype))
        # World-frame statistics of every target's initial pose over the demonstrations: the
        # paper's rough estimate of a free parameter (§5.2) and the scale of its search.
        for name in spec.targets:
            self.register_buffer(f"initial_mean_{name}", POSE.identity(dtype=dtype).clone())
            self.register_buffer(f"initial_std_{name}", torch.ones(4, dtype=dtype))

    # -- accessors -----------------------------------------------------------------------------
    @property
    def name(self) -> str:
        return self.spec.name

    @property
    def n_components(self) -> int:
        return self.trajectory.n_components

    @property
    def dynamics(self):
        """The HSMM dynamics (:class:`tptorch.models.hsmm.HSMMDynamics`)."""
        return self.trajectory.dynamics

    @property
    def log_priors(self) -> Tensor:
        """log π_k, ``(K,)``."""
        return self.trajectory.gmm.log_weights

    def extra_repr(self) -> str:
        s = self.spec
        return f"name={s.name!r}, objects={list(s.objects)}, free={list(s.free_parameters)}, frames={list(s.frames)}"

    # -- scenes --------------------------------------------------------------------------------
    def _check_scene(self, robot: Tensor, objects: Mapping[str, Tensor], free: Optional[Mapping[str, Tensor]]):
        ROBOT.check_point(robot, "robot")
        if robot.dim() != 2:
            raise ValueError(f"robot: expected shape (B, 8), got {tuple(robot.shape)}")
        B = robot.shape[0]
        free = {} if free is None else free
        for name in self.spec.objects:
            if name not in objects:
                raise ValueError(f"objects: skill {self.name!r} needs the pose of {name!r}, got {sorted(objects)}")
        for name in self.spec.free_parameters:
            if name not in free:
                raise ValueError(f"free: skill {self.name!r} needs free parameter {name!r}, got {sorted(free)}")
        for table, what in ((objects, "objects"), (free, "free")):
            for name, p in table.items():
                if name in self.spec.targets:
                    POSE.check_point(p, f"{what}[{name!r}]")
                    if tuple(p.shape) != (B, 7):
                        raise ValueError(f"{what}[{name!r}]: expected shape ({B}, 7) (B from robot), got {tuple(p.shape)}")
        return free

    def frames(self, robot: Tensor, objects: Mapping[str, Tensor], free: Optional[Mapping[str, Tensor]] = None,
               *, validate: bool = True) -> dict[str, Frame]:
        """TP_a from a scene: ``robot (B, 8)``, ``objects {name: (B, 7)}``, ``free {name: (B, 7)}`` →
        {frame name: Frame of batch (B,)}."""
        if validate:
            free = self._check_scene(robot, objects, free)
        free = {} if free is None else free
        out = {}
        for f in self.spec.frames:
            if f == ROBOT_FRAME:
                pose = robot[..., :7]
            elif f in self.spec.free_parameters:
                pose = free[f]
            else:
                pose = objects[f]
            out[f] = Frame.from_pose(pose, validate=False)
        return out

    def world_components(self, robot: Tensor, objects: Mapping[str, Tensor], free: Optional[Mapping[str, Tensor]] = None,
                         *, product_iterations: Optional[int] = None, validate: bool = True,
                         frames: Optional[dict[str, Frame]] = None, components=slice(None)) -> Gaussian:
        """World Gaussians of the K components on R^3 × S^3 × R, batch ``(B, K)``: the product
        over TP_a of each frame-local Gaussian mapped by its frame."""
        if frames is None:
            frames = self.frames(robot, objects, free, validate=validate)
        gmm = self.trajectory.gmm
        pairs = []
        for p, name in enumerate(self.spec.frames):
            f = frames[name]
            f = Frame(f.position.unsqueeze(-2), f.rotation.unsqueeze(-2), validate=False)  # (B, 1)
            pairs.append((f, Gaussian(ROBOT, gmm.means[components, p], gmm.covs[components, p], validate=False)))
        return mapped_product(pairs, iterations=product_iterations)

    def confidence(self, robot: Tensor, objects: Mapping[str, Tensor], free: Optional[Mapping[str, Tensor]] = None,
                   *, product_iterations: Optional[int] = None, return_terms: bool = False,
                   trajectory_weights: str = "priors", validate: bool = True):
        """Eq. (5) for B scenes → ``(B,)``, or :class:`ConfidenceTerms` with ``return_terms``.

        ``robot (B, 8)`` is the robot state at the skill start (ξ), also frame ``r``. Any array-like
        (numpy, lists, float32) and batch shapes that broadcast are accepted, e.g. one robot state
        ``(8,)`` with object poses ``(B, 7)``; the result has the broadcast batch shape.
        """
        robot, objects, free, batch = scene_inputs(robot, objects, free)
        terms, _ = self.evaluate(robot, objects, free, product_iterations=product_iterations,
                                 trajectory_weights=trajectory_weights, validate=validate, predict=False)
        return restore(terms if return_terms else terms.total, batch)

    def predict(self, robot: Tensor, objects: Mapping[str, Tensor], free: Optional[Mapping[str, Tensor]] = None,
                *, product_iterations: Optional[int] = None, validate: bool = True):
        """Eq. (6): ``(robot_final (B, 8), objects_final {name: (B, 7)})``; objects outside O_a are
        returned unchanged (the same tensors). Inputs as in :meth:`confidence`."""
        robot, objects, free, batch = scene_inputs(robot, objects, free)
        if batch is not None:
            return restore(self.predict(robot, objects, free, product_iterations=product_iterations, validate=validate), batch)
        frames = self.frames(robot, objects, free, validate=validate)
        last = None
        if ROBOT_PREDICTION == "last_component":
            last = self.world_components(robot, objects, free, product_iterations=product_iterations, frames=frames,
                                         components=slice(-1, None)).mean[..., -1, :]
        return self._predict_from(last, objects, frames, product_iterations)

    def evaluate(self, robot: Tensor, objects: Mapping[str, Tensor], free: Optional[Mapping[str, Tensor]] = None,
                 *, product_iterations: Optional[int] = None, trajectory_weights: str = "priors",
                 validate: bool = True, predict: bool = True):
        """Confidence (eq. 5) and prediction (eq. 6) sharing one computation of the world
        components → ``(ConfidenceTerms, (robot_final, objects_final))`` (the prediction is None
        with ``predict=False``). Inputs as in :meth:`confidence`."""
        robot, objects, free, batch = scene_inputs(robot, objects, free)
        if batch is not None:
            return restore(self.evaluate(robot, objects, free, product_iterations=product_iterations,
                                         trajectory_weights=trajectory_weights, validate=validate, predict=predict), batch)
        frames = self.frames(robot, objects, free, validate=validate)
        free = {} if free is None else free
        world = self.world_components(robot, objects, free, product_iterations=product_iterations, frames=frames)
        if trajectory_weights == "priors":
            log_w = self.log_priors
        elif trajectory_weights == "initial":
            log_w = self.dynamics.log_initial
        else:
            raise ValueError(f"trajectory_weights: expected 'priors' or 'initial', got {trajectory_weights!r}")
        traj = torch.logsumexp(world.log_prob(robot.unsqueeze(-2)) + log_w, -1)
        terms = {}
        for o in self.spec.targets:
            if not self.precondition.frames_of(o):
                continue
            g = self.precondition.world(o, frames, product_iterations=product_iterations)
            pose = free[o] if o in self.spec.free_parameters else objects[o]
            terms[o] = g.log_prob(pose)
        total = traj + sum(terms.values()) if terms else traj
        result = ConfidenceTerms(total, traj, terms)
        if not predict:
            return result, None
        return result, self._predict_from(world.mean[..., -1, :], objects, frames, product_iterations)

    def _predict_from(self, last_component_mean: Optional[Tensor], objects, frames, product_iterations):
        if ROBOT_PREDICTION == "last_component":
            robot_final = last_component_mean
        else:
            pose = self.robot_effect.world(ROBOT_EFFECT, frames, product_iterations=product_iterations).mean
            robot_final = torch.cat([pose, self.final_gripper.expand(*pose.shape[:-1], 1)], -1)
        out = dict(objects)
        for o in self.spec.objects:
            out[o] = self.effect.world(o, frames, product_iterations=product_iterations).mean
        return robot_final, out

    # -- training ------------------------------------------------------------------------------
    @classmethod
    def fit(cls, spec: SkillSpec, demos: Sequence[Demonstration], n_components: Optional[int] = None, *,
            candidates: Sequence[int] = DEFAULT_CANDIDATES, restarts: int = 1, init: str = "time",
            subsample: int = DEFAULT_SUBSAMPLE, max_iter: int = 100, tol: float = 1e-3,
            ridge: RidgeLike = None, condition_regularization: Optional[ConditionRegularization] = None,
            generator: Optional[torch.Generator] = None):
        """Train a skill on its demonstrations → ``(skill, report)``.

        EM stops when the mean log-likelihood per sample of every candidate changes by less
        than ``tol`` (default 1e-3 nats, as scikit-learn) or after ``max_iter``.
        ``n_components=None`` selects K among ``candidates`` by BIC (one padded EM batch);
        candidates larger than the shortest subsampled demonstration are dropped. Frames are taken
        from each demonstration's initial poses. The report holds ``chosen_k``, ``candidates``,
        ``bic``, ``loglik_history``, ``n_demonstrations``, ``n_samples``, ``subsample`` and
        ``train_s``.
        """
        t0 = time.perf_counter()
        if not isinstance(spec, SkillSpec):
            raise TypeError(f"spec: expected a SkillSpec, got {type(spec).__name__}")
        demos = _check_demos(spec, demos)
        seqs = demo_sequences(spec, demos)
        shortest = min(s.shape[0] for s in seqs) // subsample
        if n_components is not None:
            cands = [int(n_components)]
        else:
            cands = [int(k) for k in candidates if int(k) <= shortest]
            if not cands:
                raise ValueError(f"candidates: none of {list(candidates)} fits the shortest demonstration "
                                 f"({shortest} samples after subsampling by {subsample}); lower them or subsample")
        traj, rep = TPHSMM.fit_select(ROBOT, seqs, cands, subsample=subsample, init=init, restarts=restarts,
                                      max_iter=max_iter, tol=tol, ridge=ridge, generator=generator)
        skill = cls.from_trajectory(spec, demos, traj, condition_regularization=condition_regularization)
        report = {
            "skill": spec.name, "chosen_k": traj.n_components, "candidates": rep["candidates"],
            "bic": rep["bic"].squeeze(-1).tolist(), "loglik_history": rep["history"],
            "n_demonstrations": len(demos), "n_samples": rep["n_samples"], "subsample": subsample,
            "train_s": time.perf_counter() - t0,
        }
        return skill, report

    @classmethod
    def from_trajectory(cls, spec: SkillSpec, demos: Sequence[Demonstration], trajectory: TPHSMM, *,
                        condition_regularization: Optional[ConditionRegularization] = None) -> "Skill":
        """A skill from a trained trajectory model: fits the precondition, effect and robot-effect
        models on the demonstrations (the part of :meth:`fit` after EM; the Lightning wrapper
        calls it too)."""
        demos = _check_demos(spec, demos)
        skill = cls(spec, trajectory.n_components, dtype=demos[0].robot.dtype)
        skill.trajectory = trajectory
        reg = CONDITION_REGULARIZATION if condition_regularization is None else condition_regularization
        frame_poses = demo_frame_poses(spec, demos)
        skill.precondition.fit(demo_frame_poses(spec, demos, spec.targets), frame_poses, regularization=reg)
        finals = {o: torch.stack([d.objects[o][-1] for d in demos]) for o in spec.objects}
        skill.effect.fit(finals, frame_poses, regularization=reg)
        robot_final = torch.stack([d.robot[-1] for d in demos])
        q = robot_final[:, 3:7]
        robot_final_pose = torch.cat([robot_final[:, :3], q / q.norm(dim=-1, keepdim=True)], -1)
        skill.robot_effect.fit({ROBOT_EFFECT: robot_final_pose}, frame_poses, regularization=reg)
        skill.final_gripper.copy_(robot_final[:, 7].mean().reshape(1))
        for name, poses in demo_frame_poses(spec, demos, spec.targets).items():
            g = Gaussian.fit(POSE, poses, ridge=0.0)
            getattr(skill, f"initial_mean_{name}").copy_(g.mean)
            w, x, y, z = poses[:, 3:7].unbind(-1)
            yaw = torch.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
            mean_yaw = torch.atan2(yaw.sin().mean(), yaw.cos().mean())
            dyaw = torch.remainder(yaw - mean_yaw + math.pi, 2 * math.pi) - math.pi
            std = torch.cat([poses[:, :3].std(0, unbiased=False), dyaw.pow(2).mean().sqrt().reshape(1)])
            getattr(skill, f"initial_std_{name}").copy_(std)
        return skill

    def demonstrated_initial_pose(self, name: str) -> tuple[Tensor, Tensor]:
        """World mean pose ``(7,)`` of target ``name`` at the start of the demonstrations and the
        standard deviation of its (x, y, z, yaw) ``(4,)``."""
        if name not in self.spec.targets:
            raise ValueError(f"name: skill {self.name!r} has targets {list(self.spec.targets)}, not {name!r}")
        return getattr(self, f"initial_mean_{name}"), getattr(self, f"initial_std_{name}")

    # -- files ---------------------------------------------------------------------------------
    def save(self, path) -> Path:
        """Write the skill to ``path`` atomically (temporary file + rename)."""
        path = Path(path)
        payload = {
            "format": _FORMAT, "format_version": FORMAT_VERSION, "spec": self.spec.to_dict(),
            "n_components": self.n_components,
            "state_dict": {k: v.detach().cpu() for k, v in self.state_dict().items()},
        }
        return atomic_write(path, lambda tmp: torch.save(payload, tmp))

    @classmethod
    def load(cls, path, *, expected_name: Optional[str] = None) -> "Skill":
        """Read a skill written by :meth:`save`; :class:`SkillFormatError` for a bad file."""
        path = Path(path)
        if not path.exists():
            raise FileNotFoundError(f"skill file {path} does not exist")
        try:
            payload = torch.load(path, map_location="cpu", weights_only=True)
        except Exception as exc:  # torch raises several types for a damaged archive
            raise SkillFormatError(f"{path}: not a readable tptorch skill file ({type(exc).__name__}: {exc}); "
                                   "re-train it with Skill.fit(...).save(path)") from None
        if not isinstance(payload, dict) or payload.get("format") != _FORMAT:
            raise SkillFormatError(f"{path}: not a tptorch skill file (missing format tag {_FORMAT!r})")
        if payload.get("format_version") != FORMAT_VERSION:
            raise SkillFormatError(f"{path}: format_version {payload.get('format_version')!r} is not supported "
                                   f"(expected {FORMAT_VERSION}); re-train and save with this tptorch")
        try:
            spec = SkillSpec.from_dict(payload["spec"])
            skill = cls(spec, int(payload["n_components"]))
            _check_dtypes(payload["state_dict"], skill.state_dict())
            skill.load_state_dict(payload["state_dict"], strict=True)
        except (KeyError, TypeError, RuntimeError, ValueError) as exc:
            msg = " ".join(str(exc).split())
            raise SkillFormatError(f"{path}: contents do not match a skill ({type(exc).__name__}: {msg})") from None
        try:
            check_skill_state(skill.state_dict())
        except ValueError as exc:
            raise SkillFormatError(f"{path}: {exc}; re-train the skill") from None
        if expected_name is not None and spec.name != expected_name:
            raise SkillFormatError(f"{path}: holds skill {spec.name!r}, expected {expected_name!r}")
        return skill


def _check_dtypes(stored: Mapping, expected: Mapping) -> None:
    """load_state_dict casts silently (an integer tensor would become a float one): refuse
    tensors whose kind (floating, bool, integer) differs from the skill's buffers."""
    for key, want in expected.items():
        got = stored.get(key)
        if isinstance(got, Tensor) and (got.is_floating_point() != want.is_floating_point() or
                                        (got.dtype == torch.bool) != (want.dtype == torch.bool)):
            raise TypeError(f"tensor {key!r} has dtype {got.dtype}, expected {want.dtype}")


def load_library(directory, names: Optional[Sequence[str]] = None) -> dict[str, "Skill"]:
    """The skills in ``directory`` (or just ``names``) → {skill name: Skill}.

    A directory written by ``train.py library`` holds a ``manifest.json`` (see
    :mod:`tptorch.library`); its skill files must match the manifest's content hashes, and a
    ``*.skill`` file that the manifest does not list is refused (a library that mixes runs is an
    error, never a silent mix). A directory without a manifest (skills saved one by one with
    :meth:`Skill.save` or ``train.py fit``) is loaded file by file; two files holding one skill
    name are refused, naming both.
    """
    from .library import load_library as _load

    return _load(directory, names)


# ---------------------------------------------------------------------------------------------
# automatic frame choice
# ---------------------------------------------------------------------------------------------


def heldout_world_loglik(skill: Skill, demos: Sequence[Demonstration], *, subsample: int = DEFAULT_SUBSAMPLE) -> Tensor:
    """Mean per-step world-frame log-likelihood of each demonstration's robot trajectory under
    the skill's mixture in that demonstration's scene: log Σ_k π_k N(ξ_t | μ̂_k, Σ̂_k) → (M,)."""
    spec = skill.spec
    poses = demo_frame_poses(spec, demos, spec.frames)
    robot0 = torch.stack([d.robot[0] for d in demos])
    objects = {n: poses[n] for n in spec.frames if n in spec.objects}
    free = {n: poses[n] for n in spec.frames if n in spec.free_parameters}
    frames = {n: Frame.from_pose(poses[n], validate=False) for n in spec.frames}
    world = skill.world_components(robot0, objects, free, frames=frames)  # (M, K)
    out = []
    for m, d in enumerate(demos):
        xi = d.robot[::subsample]  # (T, 8)
        lp = world[m].log_prob(xi[:, None, :]) + skill.log_priors  # (T, K)
        out.append(torch.logsumexp(lp, -1).mean())
    return torch.stack(out)


def choose_frames(spec: SkillSpec, demos: Sequence[Demonstration], candidates: Optional[Sequence[Sequence[str]]] = None,
                  *, n_components: Optional[int] = None, folds: int = 3, subsample: int = DEFAULT_SUBSAMPLE,
                  **fit_kw):
    """Choose TP_a among candidate frame sets by held-out likelihood.

    Criterion: ``folds``-fold cross-validation over demonstrations (fold i holds out demonstrations
    i, i + folds, ...); for each candidate set the skill is trained on the other demonstrations and
    scored by :func:`heldout_world_loglik` on the held-out ones (mean nats per time step of the
    world-frame robot trajectory — comparable across frame sets, unlike the frame-local
    likelihood whose dimension grows with P). Highest mean wins. ``candidates`` default: every
    non-empty subset of O_a ∪ F_a ∪ {r}. ``n_components``: fixed K for the comparison (default:
    the K that BIC picks with all candidate frames).

    Returns ``(best spec, report)`` with report ``{"scores": {frames tuple: mean}, "per_fold":
    {frames tuple: [fold means]}, "chosen": frames tuple, "n_components": K}``.
    """
    demos = _check_demos(spec, demos)
    choices = spec.frame_choices
    if candidates is None:
        candidates = [c for n in range(1, len(choices) + 1) for c in itertools.combinations(choices, n)]
    candidates = [tuple(c) for c in candidates]
    for c in candidates:
        spec.replace_frames(c)  # validates names
    M = len(demos)
    if not 2 <= folds <= M:
        raise ValueError(f"folds: expected 2 <= folds <= {M} (number of demonstrations), got {folds}")
    if n_components is None:
        _, rep = Skill.fit(spec.replace_frames(choices), demos, subsample=subsample, **fit_kw)
        n_components = rep["chosen_k"]
    scores, per_fold = {}, {}
    for c in candidates:
        s = spec.replace_frames(c)
        fold_means = []
        for i in range(folds):
            test = [d for j, d in enumerate(demos) if j % folds == i]
            train = [d for j, d in enumerate(demos) if j % folds != i]
            sk, _ = Skill.fit(s, train, n_components, subsample=subsample, **fit_kw)
            fold_means.append(float(heldout_world_loglik(sk, test, subsample=subsample).mean()))
        per_fold[c] = fold_means
        scores[c] = sum(fold_means) / len(fold_means)
    best = max(scores, key=lambda c: scores[c] if math.isfinite(scores[c]) else -math.inf)
    return spec.replace_frames(best), {"scores": scores, "per_fold": per_fold, "chosen": best,
                                       "n_components": n_components}
