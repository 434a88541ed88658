"""Lightning wrapper of a skill's EM (the only library module that imports Lightning).

``python train.py fit --config configs/skills/<skill>.yaml`` builds, through LightningCLI:

- :class:`SkillDataModule` (config section ``data``): the skill's spec (objects, free parameters,
  frames — or ``frames: auto``, resolved by :func:`tptorch.skill.choose_frames`), its
  demonstrations, and the EM data derived from them exactly as :meth:`tptorch.skill.Skill.fit`
  does (each demonstration seen from every frame, every ``subsample``-th step, concatenated). Its
  dataloader yields that whole set once per epoch, so one epoch = one training step = one EM
  iteration.
- :class:`SkillEMModule` (section ``model``): holds the padded batch of candidate TP-GMMs (every
  candidate K × restarts, as :meth:`TPGMM.fit_select` builds it), initialised in ``setup``;
  ``training_step`` runs one M-step + E-step of the pure functions
  :func:`tptorch.models.tp_gmm.m_step` / :func:`~tptorch.models.tp_gmm.e_step` under
  ``torch.no_grad`` and logs the log-likelihood, BIC, convergence delta, expected state occupancy
  and step time; at the end it picks K by BIC, orders the components in time, fits the HSMM
  dynamics and the precondition/effect models (the same calls as ``Skill.fit``), logs the state
  durations and writes the skill file (atomic) plus a JSON report.
- :class:`EMConvergence` (added by ``SkillEMModule.configure_callbacks``): stops the trainer when
  the mean per-sample log-likelihood of every candidate changed by less than ``tol`` — the stopping
  rule of :meth:`TPGMM.fit`, so the Lightning loop ends on the same parameters as ``Skill.fit``
  with the same data and start (``tests/test_training.py`` checks this).

Iteration order. ``TPGMM.fit`` alternates E, check, M from the initial parameters θ0. Here the
E-step of θ0 is done in ``setup`` and each step is M then E, so step i produces θ_i and its
log-likelihood; stopping after step i keeps θ_i, exactly the θ at which ``fit`` breaks; after
``max_epochs`` steps without convergence both end on θ_max_epochs (``fit`` warns then; so does this).
"""

from __future__ import annotations

import math
import os
import time
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Optional, Sequence, Union

import lightning.pytorch as L
import torch
from lightning.pytorch.callbacks import Callback
from torch import Tensor
from torch.utils.data import DataLoader, Dataset

from .data import Demonstration, load, load_library
from .manifolds import ROBOT
from .models.conditions import CONDITION_REGULARIZATION, ConditionRegularization
from .models.tp_gmm import TPGMM, Regularization, bic, demonstration_phase, e_step, keep_converged, m_step
from .models.tp_hsmm import DEFAULT_SUBSAMPLE, TPHSMM
from .settings import warn
from .skill import DEFAULT_CANDIDATES, Skill, SkillSpec, _check_demos, choose_frames, demo_sequences
from .validation import write_json

__all__ = [
    "EMConvergence",
    "SkillData",
    "SkillDataModule",
    "SkillEMModule",
    "finish_skill",
    "load_demonstrations",
    "write_json",
]


# ---------------------------------------------------------------------------------------------
# lightning-independent helpers (train.py's plain library path mirrors them)
# ---------------------------------------------------------------------------------------------


def load_demonstrations(skill: str, demos: Union[str, os.PathLike], field_name: str = "data.demos") -> list[Demonstration]:
    """Demonstrations of ``skill`` from a ``.npz`` file, or from a directory of them (matched by
    the skill name stored in each file). Errors name ``field_name`` and the fix."""
    path = Path(demos)
    if not path.exists():
        raise FileNotFoundError(f"{field_name}: demonstration file or directory {str(path)!r} does not exist; "
                                "record demonstrations first (tptorch.sim) or fix the path in the config")
    if path.is_dir():
        library = load_library(path)
        if skill not in library:
            raise ValueError(f"{field_name}: no demonstrations of skill {skill!r} in {str(path)!r} "
                             f"(found skills {sorted(library)})")
        return library[skill]
    out = load(path)
    if out[0].skill != skill:
        raise ValueError(f"{field_name}: {str(path)!r} holds demonstrations of {out[0].skill!r}, "
                         f"not of {skill!r}; fix data.skill or data.demos")
    return out


def _ridge(ridge: Optional[dict]) -> Optional[Tensor]:
    if ridge is None:
        return None
    try:
        return Regularization(**ridge).ridge_for(ROBOT)
    except TypeError:
        raise ValueError(f"model.ridge: expected keys among position, orientation, gripper, got {sorted(ridge)}") from None


def _condition_regularization(reg: Optional[dict]) -> ConditionRegularization:
    if reg is None:
        return CONDITION_REGULARIZATION
    try:
        return ConditionRegularization(**reg)
    except TypeError:
        raise ValueError("model.condition_regularization: expected keys among position, orientation, shrinkage, "
                         f"got {sorted(reg)}") from None


# ---------------------------------------------------------------------------------------------
# data
# ---------------------------------------------------------------------------------------------


@dataclass
class SkillData:
    """Everything EM needs about one skill's demonstrations.

    ``seqs``: list of M tensors ``(T_m, P, 8)`` (full rate, each frame's view); ``x (N, P, 8)``: the
    subsampled, concatenated EM data; ``phase (N,)`` in [0, 1): each sample's position in time
    within its demonstration; ``frame_choice``: the report of :func:`choose_frames` when frames were
    chosen automatically, else None.
    """

    spec: SkillSpec
    demos: list[Demonstration]
    seqs: list[Tensor]
    x: Tensor
    phase: Tensor
    subsample: int
    frame_choice: Optional[dict] = None

    @classmethod
    def build(cls, spec: SkillSpec, demos: Sequence[Demonstration], subsample: int,
              frame_choice: Optional[dict] = None) -> "SkillData":
        demos = _check_demos(spec, demos)
        if isinstance(subsample, bool) or not isinstance(subsample, int) or subsample < 1:
            raise ValueError(f"data.subsample: expected a positive int (keep every n-th time step), got {subsample!r}")
        seqs = demo_sequences(spec, demos)
        # As TPHSMM.fit_select: every subsample-th step, phase = index / length of the kept samples.
        sub = [s[::subsample] for s in seqs]
        x = torch.cat(sub)
        phase = demonstration_phase([s.shape[0] for s in sub], dtype=x.dtype)
        return cls(spec, demos, seqs, x, phase, subsample, frame_choice)


class _WholeSet(Dataset):
    """One item: the whole EM data set (one epoch = one EM iteration)."""

    def __init__(self, x: Tensor):
        self.x = x

    def __len__(self) -> int:
        return 1

    def __getitem__(self, i: int) -> Tensor:
        return self.x


def _single(batch: list[Tensor]) -> Tensor:
    return batch[0]


def frame_choice_json(report: dict) -> dict:
    """choose_frames' report with frame tuples turned into strings (for JSON and tables)."""
    return {"chosen": list(report["chosen"]), "n_components": report["n_components"],
            "scores": {"+".join(k): v for k, v in report["scores"].items()},
            "per_fold": {"+".join(k): v for k, v in report["per_fold"].items()}}


class SkillDataModule(L.LightningDataModule):
    """A skill's spec and demonstrations (config section ``data``).

    Args:
        skill: the skill's name (must match the name stored in the demonstration file).
        demos: a ``.npz`` demonstration file, or a directory of them (the skill is picked by name).
        objects: O_a. free_parameters: F_a.
        frames: TP_a as a list of names among objects, free parameters and ``"r"``; ``"all"``
            (default, the paper's rule of thumb: every object, free parameter and ``r``); or
            ``"auto"`` to choose them with :func:`tptorch.skill.choose_frames` (held-out likelihood).
        frame_candidates: candidate frame sets for ``auto`` (default: every non-empty subset).
        frame_folds: cross-validation folds for ``auto``.
        frame_n_components: fixed K for the ``auto`` comparison (default: BIC's choice with all frames).
        subsample: keep every n-th time step for EM (50 Hz → 10 Hz with 5).
    """

    def __init__(self, skill: str, demos: str, objects: list[str], free_parameters: list[str] = [],
                 frames: Union[list[str], str] = "all", frame_candidates: Optional[list[list[str]]] = None,
                 frame_folds: int = 3, frame_n_components: Optional[int] = None,
                 subsample: int = DEFAULT_SUBSAMPLE):
        super().__init__()
        self.save_hyperparameters()
        auto = frames == "auto"
        if isinstance(frames, str) and frames not in ("auto", "all"):
            raise ValueError(f"data.frames: expected a list of frame names, 'all' or 'auto', got {frames!r}")
        # Validates names now (unknown frame → ValueError naming the frame and the choices).
        all_frames = (*objects, *free_parameters, "r")
        try:
            self.spec = SkillSpec(skill, tuple(objects), tuple(free_parameters), all_frames if isinstance(frames, str) else tuple(frames))
        except ValueError as exc:
            raise ValueError(f"data.{exc}") from None
        self.auto = auto
        self.demos = load_demonstrations(skill, demos)
        self.data: Optional[SkillData] = None

    def setup(self, stage: str) -> None:
        if self.data is not None:
            return
        hp = self.hparams
        spec, choice = self.spec, None
        if self.auto:
            kw = {} if hp.frame_n_components is None else {"n_components": hp.frame_n_components}
            spec, report = choose_frames(spec, self.demos, hp.frame_candidates, folds=hp.frame_folds,
                                         subsample=hp.subsample, **kw)
            choice = frame_choice_json(report)
        self.data = SkillData.build(spec, self.demos, hp.subsample, choice)

    def train_dataloader(self) -> DataLoader:
        return DataLoader(_WholeSet(self.data.x), batch_size=1, collate_fn=_single, num_workers=0)


# ---------------------------------------------------------------------------------------------
# the end of training: the same steps as TPHSMM.fit_select + Skill.fit after EM
# ---------------------------------------------------------------------------------------------


def finish_skill(data: SkillData, em: TPGMM, candidates: Sequence[int], restarts: int, loglik: Tensor,
                 history: Tensor, *, condition_regularization: Optional[ConditionRegularization] = None):
    """Choose K by BIC from the fitted candidate batch ``em`` (batch ``(C, restarts)``), order the
    components in time, fit the HSMM dynamics and the condition models → ``(skill, report)``.

    ``loglik (C, restarts, N)``: per-sample log-likelihoods of ``em``'s current parameters;
    ``history (iters, C, restarts)``: mean log-likelihood per E-step.
    """
    spec, x, phase = data.spec, data.x, data.phase
    C = len(candidates)
    P = len(spec.frames)
    ll = loglik.sum(-1)
    scores = bic(ll, torch.tensor(candidates)[:, None].expand(C, restarts), P, ROBOT, x.shape[0])
    scores = torch.where(torch.isfinite(scores), scores, torch.full_like(scores, math.inf))
    best = int(scores.reshape(-1).argmin())
    c, r = divmod(best, restarts)
    em.history = history
    gmm = em.select((c, r))
    traj = TPHSMM.from_mixture(gmm, x, phase, data.seqs)
    skill = Skill.from_trajectory(spec, data.demos, traj, condition_regularization=condition_regularization)
    report = {
        "skill": spec.name, "chosen_k": int(candidates[c]), "candidates": list(candidates),
        "bic": scores.squeeze(-1).tolist(), "loglik_history": history, "n_demonstrations": len(data.demos),
        "n_samples": int(x.shape[0]), "subsample": data.subsample,
    }
    return skill, report


def report_json(report: dict, skill: Skill, data: SkillData) -> dict:
    """A JSON-able summary of a training report (history reduced to the chosen candidate's curve)."""
    rate = data.demos[0].rate_hz
    hist = report["loglik_history"]
    k_idx = report["candidates"].index(report["chosen_k"])
    out = {k: v for k, v in report.items() if k != "loglik_history"}
    out.update(
        frames=list(skill.spec.frames), objects=list(skill.spec.objects),
        free_parameters=list(skill.spec.free_parameters),
        loglik_curve=hist[:, k_idx].reshape(hist.shape[0], -1)[:, 0].tolist(), iterations=int(hist.shape[0]),
        duration_mean_s=(skill.dynamics.duration_mean / rate).tolist(),
        duration_std_s=(skill.dynamics.duration_std / rate).tolist(),
        demo_lengths_s=[d.duration_s for d in data.demos],
    )
    if data.frame_choice is not None:
        out["frame_choice"] = data.frame_choice
    return out


# ---------------------------------------------------------------------------------------------
# the Lightning module
# ---------------------------------------------------------------------------------------------


class EMConvergence(Callback):
    """Stop when ``pl_module.loglik_delta`` (max over candidates of the change of the mean
    per-sample log-likelihood, nats) falls below ``tol`` (default: the module's ``tol``)."""

    def __init__(self, tol: Optional[float] = None):
        self.tol = tol

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx) -> None:
        tol = pl_module.hparams.tol if self.tol is None else self.tol
        if pl_module.loglik_delta < tol:
            pl_module.converged = True
            trainer.should_stop = True


class SkillEMModule(L.LightningModule):
    """One skill's TP-HSMM EM as a LightningModule (config section ``model``).

    Args:
        out: where the skill file is written at the end (None: not written); a JSON report goes
            next to it (``.json``) and, with ``figure``, a PNG of the demonstrations and Gaussians.
        candidates: candidate numbers of components (BIC picks one); ignored with ``n_components``.
        n_components: fixed K.
        init: "time" (deterministic, restarts ignored) or "kmeans".
        restarts: EM restarts per candidate (kmeans init).
        tol: convergence threshold on the mean per-sample log-likelihood (nats).
        ridge: TP-GMM covariance ridge ``{position, orientation, gripper}`` (m², rad², m²);
            default :data:`tptorch.models.tp_gmm.REGULARIZATION`.
        condition_regularization: ``{position, orientation, shrinkage}`` of the precondition and
            effect Gaussians; default :data:`tptorch.models.conditions.CONDITION_REGULARIZATION`.
        seed: seed of the generator for kmeans starts (default: ``torch.initial_seed()``, i.e. the
            CLI's ``seed_everything``).
        figure: PNG path for :func:`tptorch.figures.plot_skill` (None: no figure).

    The number of EM iterations is capped by the trainer's ``max_epochs``.
    """

    def __init__(self, out: Optional[str] = None, candidates: list[int] = list(DEFAULT_CANDIDATES),
                 n_components: Optional[int] = None, init: str = "time", restarts: int = 1, tol: float = 1e-3,
                 ridge: Optional[dict] = None, condition_regularization: Optional[dict] = None, seed: Optional[int] = None,
                 figure: Optional[str] = None):
        super().__init__()
        self.save_hyperparameters()
        self.automatic_optimization = False
        if init not in ("time", "kmeans"):
            raise ValueError(f"model.init: expected 'time' or 'kmeans', got {init!r}")
        if not (isinstance(tol, (int, float)) and tol > 0):
            raise ValueError(f"model.tol: expected a positive number (nats per sample), got {tol!r}")
        self._ridge = _ridge(ridge)
        self._condition_reg = _condition_regularization(condition_regularization)
        self.em: Optional[TPGMM] = None
        self.loglik_delta = math.inf
        self.converged = False
        self.skill: Optional[Skill] = None
        self.report: Optional[dict] = None

    # -- setup: the candidate batch and its initial E-step ------------------------------------
    def setup(self, stage: str) -> None:
        if self.em is not None:
            return
        dm = self.trainer.datamodule
        if dm is None or getattr(dm, "data", None) is None:
            raise ValueError("SkillEMModule needs a SkillDataModule (trainer.fit(module, datamodule=...))")
        self.init_from(dm.data)

    def init_from(self, data: SkillData) -> None:
        """Build and initialise the candidate batch on ``data`` (as TPGMM.fit_select + fit)."""
        hp = self.hparams
        self.data = data
        self._t0 = time.perf_counter()
        shortest = min(s.shape[0] for s in data.seqs) // data.subsample
        if hp.n_components is not None:
            cands = [int(hp.n_components)]
        else:
            cands = [int(k) for k in hp.candidates if int(k) <= shortest]
            if not cands:
                raise ValueError(f"model.candidates: none of {list(hp.candidates)} fits the shortest demonstration "
                                 f"({shortest} samples after subsampling by {data.subsample}); lower them or "
                                 "lower data.subsample")
        if max(cands) > shortest:
            raise ValueError(f"model.n_components: {max(cands)} is more than the shortest demonstration's "
                             f"{shortest} samples after subsampling by {data.subsample}")
        x = data.x
        if x.shape[0] < 2 * max(cands):
            raise ValueError(f"data: {x.shape[0]} samples cannot support {max(cands)} components; lower the candidates")
        restarts = 1 if hp.init == "time" else int(hp.restarts)
        C, Kmax = len(cands), max(cands)
        active = torch.arange(Kmax)[None, :] < torch.tensor(cands)[:, None]
        active = active[:, None, :].expand(C, restarts, Kmax).clone()
        self.candidates, self.restarts = cands, restarts
        seed = torch.initial_seed() if hp.seed is None else int(hp.seed)
        gen = torch.Generator().manual_seed(seed) if hp.init == "kmeans" else None
        with torch.no_grad():
            em = TPGMM(ROBOT, Kmax, len(data.spec.frames), batch_shape=(C, restarts), active=active, dtype=x.dtype)
            em.initialize(x, init=hp.init, phase=data.phase, generator=gen, ridge=self._ridge)
            self._resp, loglik = e_step(em, x)
        self.em = em
        self._loglik = loglik
        self._history = [loglik.mean(-1)]
        self._done = torch.zeros(C, restarts, dtype=torch.bool)  # converged entries keep their parameters

    def configure_optimizers(self):
        return None  # EM has closed-form updates: no optimizer

    def configure_callbacks(self):
        return [EMConvergence()]

    # -- one EM iteration ----------------------------------------------------------------------
    def training_step(self, batch: Tensor, batch_idx: int):
        x = batch
        t0 = time.perf_counter()
        with torch.no_grad():
            params = keep_converged(self.em, m_step(self.em, x, self._resp, ridge=self._ridge), self._done)
            self.em.set_parameters(params, validate=False)
            self._resp, self._loglik = e_step(self.em, x)
        step_s = time.perf_counter() - t0
        mean_ll = self._loglik.mean(-1)  # (C, R)
        delta = (mean_ll - self._history[-1]).abs()
        # As TPGMM.fit: an entry whose change fell below tol keeps its parameters from now on.
        self._done |= delta < self.hparams.tol
        self.loglik_delta = float(delta.max())
        self._history.append(mean_ll)
        self._log_step(x, mean_ll, step_s)
        return None

    def _log_step(self, x: Tensor, mean_ll: Tensor, step_s: float) -> None:
        C, R = len(self.candidates), self.restarts
        P = len(self.data.spec.frames)
        ks = torch.tensor(self.candidates)[:, None].expand(C, R)
        scores = bic(self._loglik.sum(-1), ks, P, ROBOT, x.shape[0])
        best = int(torch.nan_to_num(scores, nan=math.inf).reshape(-1).argmin())
        c, r = divmod(best, R)
        metrics = {"loglik": float(mean_ll[c, r]), "bic": float(scores[c, r]), "best_k": float(self.candidates[c]),
                   "loglik_delta": self.loglik_delta, "em_step_ms": 1e3 * step_s}
        for i, k in enumerate(self.candidates):
            metrics[f"loglik_k/{k}"] = float(mean_ll[i].max())
            metrics[f"bic_k/{k}"] = float(scores[i].min())
        # Expected time spent in each component per demonstration (s), best candidate.
        rate = self.data.demos[0].rate_hz
        occ = self._resp.reshape(C, R, *self._resp.shape[-2:])[c, r].sum(0)
        occ = occ * self.data.subsample / rate / len(self.data.demos)
        for k in range(self.candidates[c]):
            metrics[f"occupancy_s/{k}"] = float(occ[k])
        self.log_dict(metrics, on_step=True, on_epoch=False, batch_size=1)
        self.log("ll", metrics["loglik"], prog_bar=True, on_step=True, on_epoch=False, logger=False, batch_size=1)
        self.log("K", metrics["best_k"], prog_bar=True, on_step=True, on_epoch=False, logger=False, batch_size=1)

    # -- the end: dynamics, conditions, file ---------------------------------------------------
    def on_train_end(self) -> None:
        self.finish()
        hp = self.hparams
        if self.logger is not None:
            step = len(self._history) - 1
            rate = self.data.demos[0].rate_hz
            metrics = {f"duration_s/{k}": float(v) for k, v in enumerate(self.skill.dynamics.duration_mean / rate)}
            metrics.update({f"duration_std_s/{k}": float(v)
                            for k, v in enumerate(self.skill.dynamics.duration_std / rate)})
            metrics.update(chosen_k=float(self.skill.n_components), train_s=self.report["train_s"])
            # hp_metric (TensorBoard's HPARAMS tab): the chosen model's final mean log-likelihood per sample
            hist = self.report["loglik_history"]
            k_idx = list(self.report["candidates"]).index(self.report["chosen_k"])
            metrics["hp_metric"] = float(hist[-1, k_idx].reshape(-1).max())
            self.logger.log_metrics(metrics, step=step)
            self.logger.save()
        if hp.out is not None:
            self.save_outputs(hp.out, hp.figure)
            if self.logger is not None:
                _log_figure(self.logger, hp.figure, len(self._history) - 1)

    def finish(self) -> Skill:
        """Model selection, dynamics and conditions from the current EM state → the skill."""
        if not self.converged:
            last = self.loglik_delta
            warn(f"SkillEMModule: EM not converged after {len(self._history) - 1} iterations (last change "
                 f"{last:.2e} >= tol {self.hparams.tol:.0e} nats per sample); raise trainer.max_epochs")
        with torch.no_grad():
            skill, report = finish_skill(self.data, self.em, self.candidates, self.restarts, self._loglik,
                                         torch.stack(self._history), condition_regularization=self._condition_reg)
        report["train_s"] = time.perf_counter() - self._t0
        report["converged"] = self.converged
        self.skill, self.report = skill, report
        return skill

    def save_outputs(self, out: str, figure: Optional[str] = None) -> dict:
        """Write the skill file, its JSON report and (optionally) the figure."""
        path = self.skill.save(out)
        summary = report_json(self.report, self.skill, self.data)
        write_json(path.with_suffix(".json"), summary)
        from .library import record_replacement

        # Into a trained library's directory: keep its manifest true (else loading refuses it).
        record_replacement(path, {"by": "train.py fit", "hparams": dict(self.hparams)})
        if figure is not None:
            from .figures import plot_skill

            plot_skill(self.skill, self.data.demos, figure, subsample=self.data.subsample)
        return summary


def config_saver():
    """LightningCLI's config-saving callback class, except that without a logger
    (``--trainer.logger false``) it writes nothing: Lightning would write ``config.yaml`` into
    the working directory, outside every path the user named."""
    from lightning.pytorch.cli import SaveConfigCallback

    class ConfigNextToLogs(SaveConfigCallback):
        def setup(self, trainer, pl_module, stage: str) -> None:
            if trainer.logger is None:
                self.already_saved = True
                return
            super().setup(trainer, pl_module, stage)

    return ConfigNextToLogs


def _log_figure(writer, figure, step: int) -> None:
    """Each skill's check figure as an image in TensorBoard (tag ``figure``); ``writer``: a
    Lightning logger or a ``SummaryWriter``."""
    if writer is None or figure is None or not Path(figure).exists():
        return
    import matplotlib.image

    img = matplotlib.image.imread(str(figure))
    if img.dtype != "uint8":
        img = (img * 255).clip(0, 255).astype("uint8")
    writer = getattr(writer, "experiment", writer)
    writer.add_image("figure", img[..., :3], global_step=step, dataformats="HWC")


def log_report_to_tensorboard(log_dir, name: str, report: dict, summary: dict, figure=None, hparams=None) -> str:
    """TensorBoard logs of a plain (``Skill.fit``) training with the scalars the Lightning module
    logs: per EM iteration ``loglik`` (chosen K) and ``loglik_k/<K>``; at the end ``bic_k/<K>``,
    ``duration_s/<k>``, ``duration_std_s/<k>``, ``chosen_k``, ``train_s``; the figure as an image;
    ``hp_metric`` = the chosen model's final mean log-likelihood per sample. Returns the run's directory."""
    from lightning.pytorch.loggers import TensorBoardLogger

    logger = TensorBoardLogger(str(log_dir), name=name, default_hp_metric=False)
    hist = report["loglik_history"]  # (iterations, candidates, restarts)
    hist = hist.reshape(hist.shape[0], hist.shape[1], -1)
    cands = list(report["candidates"])
    for i in range(hist.shape[0]):
        m = {"loglik": float(hist[i, cands.index(report["chosen_k"])].max())}
        m.update({f"loglik_k/{k}": float(hist[i, j].max()) for j, k in enumerate(cands)})
        logger.log_metrics(m, step=i)
    last = hist.shape[0] - 1
    bic_values = torch.as_tensor(report["bic"], dtype=torch.float64).reshape(len(cands), -1)
    end = {f"bic_k/{k}": float(bic_values[j].min()) for j, k in enumerate(cands)}
    end.update({f"duration_s/{k}": float(v) for k, v in enumerate(summary["duration_mean_s"])})
    end.update({f"duration_std_s/{k}": float(v) for k, v in enumerate(summary["duration_std_s"])})
    end.update(chosen_k=float(report["chosen_k"]), train_s=float(summary.get("train_s", 0.0)))
    logger.log_metrics(end, step=last)
    hp = {"skill": name, "frames": ",".join(summary["frames"]), "candidates": ",".join(map(str, cands)),
          "chosen_k": int(report["chosen_k"]), **(hparams or {})}
    logger.log_hyperparams(hp, {"hp_metric": m["loglik"]})
    _log_figure(logger, figure, last)
    logger.save()
    logger.finalize("success")
    return logger.log_dir


def quiet_lightning() -> None:
    """Silence Lightning's advice that does not apply to EM on a one-item data set."""
    for pattern in (".*does not have many workers.*", ".*number of training batches.*",
                    ".*configure_optimizers` returned `None`.*", ".*GPU available but not used.*",
                    ".*LeafSpec.*", ".*Checkpoint directory.*"):
        warnings.filterwarnings("ignore", message=pattern)
    # Ctrl-C: the command line prints its own one line ("train.py: interrupted", exit 130).
    import logging

    logger = logging.getLogger("lightning.fabric.utilities.rank_zero")
    if not any(isinstance(f, _NoInterruptNotice) for f in logger.filters):
        logger.addFilter(_NoInterruptNotice())


class _NoInterruptNotice:
    def filter(self, record) -> bool:
        return "Detected KeyboardInterrupt" not in record.getMessage()


# ---------------------------------------------------------------------------------------------
# skill configs (configs/skills/<skill>.yaml) and the whole library
# ---------------------------------------------------------------------------------------------


def _init_keys(cls) -> set[str]:
    import inspect

    return {n for n in inspect.signature(cls.__init__).parameters if n != "self"}


def read_skill_config(path: Union[str, os.PathLike]) -> dict:
    """Read a LightningCLI skill config (``data``, ``model``, ``trainer``, ``seed_everything``
    sections) and check its keys → the parsed dict. Errors name the file and the key."""
    from .validation import check_finite_tree, read_yaml

    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"skill config {str(path)!r} does not exist (see configs/skills/ for examples)")
    cfg = read_yaml(path, "skill config") or {}
    check_finite_tree(cfg, str(path))
    if not isinstance(cfg, dict):
        raise ValueError(f"{path}: expected a mapping with sections data, model, trainer; got {type(cfg).__name__}")
    unknown = set(cfg) - {"data", "model", "trainer", "seed_everything", "ckpt_path"}
    if unknown:
        raise ValueError(f"{path}: unknown section(s) {sorted(unknown)}; expected data, model, trainer, seed_everything")
    for section, cls, required in (("data", SkillDataModule, {"skill", "demos", "objects"}), ("model", SkillEMModule, set())):
        sec = cfg.get(section) or {}
        if not isinstance(sec, dict):
            raise ValueError(f"{path}: {section}: expected a mapping, got {type(sec).__name__}")
        allowed = _init_keys(cls)
        bad = set(sec) - allowed
        if bad:
            raise ValueError(f"{path}: {section}.{sorted(bad)[0]}: unknown key; expected one of {sorted(allowed)}")
        missing = required - set(sec)
        if missing:
            raise ValueError(f"{path}: {section}.{sorted(missing)[0]}: required key missing")
        cfg[section] = sec
    cfg.setdefault("trainer", {})
    return cfg


def _fig2_row(summary: dict, train_s: float) -> dict:
    row = {"skill": summary["skill"], "M_a": summary["n_demonstrations"], "K_a": summary["chosen_k"],
           "TP_a": summary["frames"], "O_a": summary["objects"], "F_a": summary["free_parameters"],
           "train_s": train_s, "n_samples": summary["n_samples"], "iterations": summary["iterations"],
           "candidates": summary["candidates"]}
    if "frame_choice" in summary:
        row["frames_auto"] = summary["frame_choice"]
    return row


def train_skill(cfg: dict, *, demos_dir: Optional[str] = None, out_dir: Union[str, os.PathLike] = "outputs/skills",
                figures_dir: Optional[Union[str, os.PathLike]] = "outputs/figures", seed: int = 0,
                engine: str = "plain", log_dir: Union[str, os.PathLike] = "outputs/lightning_logs",
                config_name: str = "config") -> dict:
    """Train one skill from a parsed skill config → its Fig. 2 row.

    ``engine="plain"``: :meth:`Skill.fit` (no Lightning), with ``trainer.max_epochs`` as the EM
    iteration cap; ``"lightning"``: a :class:`lightning.pytorch.Trainer` with the Lightning module
    (TensorBoard logs under ``log_dir/<skill>``). Both write ``out_dir/<skill>.skill`` + ``.json``
    and, with ``figures_dir``, ``figures_dir/skill_<skill>.png``. ``demos_dir`` overrides
    ``data.demos`` (the skill is then found by name among the directory's files).
    """
    data_cfg, model_cfg = dict(cfg["data"]), dict(cfg["model"])
    name = data_cfg["skill"]
    if demos_dir is not None:
        data_cfg["demos"] = demos_dir
    out = Path(out_dir) / f"{name}.skill"
    figure = None if figures_dir is None else Path(figures_dir) / f"skill_{name}.png"
    max_iter = int(cfg["trainer"].get("max_epochs", 100))
    model_cfg.pop("out", None)
    model_cfg.pop("figure", None)
    if model_cfg.get("seed") is None:
        model_cfg["seed"] = seed
    if engine == "plain":
        try:
            dm = SkillDataModule(**data_cfg)
        except TypeError as exc:
            raise ValueError(f"{config_name}: data: {exc}") from None
        module = SkillEMModule(**model_cfg)  # validates the model section the same way
        t0 = time.perf_counter()
        dm.setup("fit")  # frames: auto runs here
        data = dm.data
        hp = module.hparams
        gen = torch.Generator().manual_seed(int(hp.seed))
        skill, report = Skill.fit(data.spec, data.demos, hp.n_components, candidates=hp.candidates,
                                  restarts=hp.restarts, init=hp.init, subsample=data.subsample, max_iter=max_iter,
                                  tol=hp.tol, ridge=module._ridge, condition_regularization=module._condition_reg,
                                  generator=gen)
        train_s = time.perf_counter() - t0
        skill.save(out)
        summary = report_json(report, skill, data)
        summary["train_s"] = train_s
        write_json(out.with_suffix(".json"), summary)
        if figure is not None:
            from .figures import plot_skill

            plot_skill(skill, data.demos, figure, subsample=data.subsample)
        if log_dir is not None:
            log_report_to_tensorboard(log_dir, name, report, summary, figure, {"engine": "plain", "seed": seed})
    elif engine == "lightning":
        quiet_lightning()
        L.seed_everything(seed, verbose=False)
        dm = SkillDataModule(**data_cfg)
        module = SkillEMModule(**model_cfg)
        from lightning.pytorch.loggers import TensorBoardLogger

        trainer = L.Trainer(max_epochs=max_iter, logger=TensorBoardLogger(str(log_dir), name=name),
                            enable_checkpointing=False, enable_model_summary=False, enable_progress_bar=False,
                            log_every_n_steps=1, num_sanity_val_steps=0, accelerator="cpu", devices=1)
        t0 = time.perf_counter()
        trainer.fit(module, datamodule=dm)
        train_s = time.perf_counter() - t0
        summary = module.save_outputs(str(out), None if figure is None else str(figure))
        if figure is not None:  # the Trainer has closed its writer by now: a new one in the same run directory
            from torch.utils.tensorboard import SummaryWriter

            writer = SummaryWriter(trainer.logger.log_dir)
            _log_figure(writer, figure, max(0, len(module._history) - 1))
            writer.close()
    else:
        raise ValueError(f"engine: expected 'plain' or 'lightning', got {engine!r}")
    return _fig2_row(summary, train_s)


def train_library(skill_configs: Sequence[Union[str, os.PathLike]], *, demos_dir: Optional[str] = None,
                  out_dir: Union[str, os.PathLike] = "outputs/skills",
                  figures_dir: Optional[Union[str, os.PathLike]] = "outputs/figures", seed: int = 0,
                  engine: str = "plain", log_dir: Union[str, os.PathLike] = "outputs/lightning_logs",
                  progress: bool = True) -> list[dict]:
    """Train every skill config (all configs are read and checked first, so a typo in the last
    one fails before any training), write the Fig. 2 table into ``out_dir`` → its rows."""
    from tqdm import tqdm

    from .figures import write_fig2_table

    cfgs = [(str(p), read_skill_config(p)) for p in skill_configs]
    names = [c["data"]["skill"] for _, c in cfgs]
    if len(set(names)) != len(names):
        raise ValueError(f"skills: skill names repeat across the configs: {names}")
    from .library import staged_library, write_manifest

    torch.manual_seed(seed)
    rows = []
    out_dir = Path(out_dir)
    # Everything is written into a staging directory that replaces out_dir only when complete
    # (tptorch.library); figures are staged too and moved next to the others afterwards.
    with staged_library(out_dir) as stage:
        fig_stage = None if figures_dir is None else stage / ".figures"
        bar = tqdm(cfgs, desc="training skills", unit="skill", disable=not progress)
        t0 = time.perf_counter()
        for path, cfg in bar:
            bar.set_postfix_str(cfg["data"]["skill"])
            rows.append(train_skill(cfg, demos_dir=demos_dir, out_dir=stage, figures_dir=fig_stage, seed=seed,
                                    engine=engine, log_dir=log_dir, config_name=path))
        total = time.perf_counter() - t0
        write_fig2_table(rows, stage, meta={"engine": engine, "seed": seed, "wall_s": total,
                                            "torch_threads": torch.get_num_threads()})
        write_manifest(stage, {"engine": engine, "seed": seed, "demos": _demo_hashes(cfgs, demos_dir),
                               "configs": {c["data"]["skill"]: {"file": p, **c} for p, c in cfgs}})
    if figures_dir is not None:
        staged = out_dir / ".figures"
        Path(figures_dir).mkdir(parents=True, exist_ok=True)
        for f in sorted(staged.glob("*")):
            os.replace(f, Path(figures_dir) / f.name)
        staged.rmdir()
    return rows


def _demo_hashes(cfgs, demos_dir) -> dict:
    """SHA-256 of every demonstration file the configs read (for the library manifest)."""
    from .validation import file_sha256

    out = {}
    for _, cfg in cfgs:
        p = Path(demos_dir if demos_dir is not None else cfg["data"]["demos"])
        for f in (sorted(p.glob("*.npz")) if p.is_dir() else [p]):
            if f.is_file() and str(f) not in out:  # a shared demos directory: hash each file once
                out[str(f)] = file_sha256(f)
    return out
