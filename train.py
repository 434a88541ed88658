"""Train skills from demonstrations.

One skill, through LightningCLI (TensorBoard logs, progress bar, early stopping on convergence)::

    python train.py fit --config configs/skills/grasp_top.yaml [--trainer.max_epochs 200 ...]

The whole library (all five skills, the Fig. 2 table and one check figure per skill)::

    python train.py library [--config configs/library.yaml] [--demos assets/demos]
                            [--out outputs/skills] [--figures outputs/figures] [--seed 0]
                            [--engine plain|lightning] [--skills grasp_top drop ...]

Lightning's other subcommands (``validate``, ``test``, ``predict``) do not apply: EM has no
validation, test or prediction loop. Skills are evaluated by planning (``plan.py``) and in
simulation (``python -m tptorch.experiments.validate``).

Threads: ``TPTORCH_NUM_THREADS`` (default 1, the fastest for these small EM problems; see main()).

``library`` reads the same skill configs as ``fit`` (their ``data`` and ``model`` sections and
``trainer.max_epochs``); ``--engine plain`` (default) trains each with ``Skill.fit`` directly,
``--engine lightning`` runs a Lightning Trainer per skill; both write TensorBoard logs under
``outputs/lightning_logs/<skill>`` (the EM scalars, the skill's figure, ``hp_metric`` = the chosen
model's final mean log-likelihood per sample). It writes ``<out>/<skill>.skill`` (+ ``.json`` report),
``<out>/table_fig2.md`` / ``.json``, ``<out>/manifest.json`` and ``<figures>/skill_<skill>.png``.
The library is built in a staging directory next to ``<out>`` and replaces ``<out>`` only when
complete (:mod:`tptorch.library`): an interrupted or failed run leaves the previous library.

Errors in a config or its inputs (unknown frame, missing demonstration file, unknown key) end the
program with exit status 2 and a one-line message naming the field and the fix; Ctrl-C with 130
and one line (:mod:`tptorch.cli`).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from tptorch.cli import command, num_threads

ROOT = Path(__file__).resolve().parent
DEFAULT_LIBRARY = "configs/library.yaml"


def _resolve(path: str) -> Path:
    """A path as given if it exists (relative to the working directory), else relative to the repo."""
    p = Path(path)
    if p.is_absolute() or p.exists():
        return p
    q = ROOT / p
    return q if q.exists() else p


def _library_settings(argv: list[str]) -> argparse.Namespace:
    from tptorch.cli import ArgumentParser

    ap = ArgumentParser(prog="train.py library", description="Train every skill of the library.")
    ap.add_argument("--config", default=None, help=f"library config (default {DEFAULT_LIBRARY} if present)")
    ap.add_argument("--demos", default=None, help="directory of demonstration files (*.npz); overrides data.demos")
    ap.add_argument("--out", default=None, help="where skill files and the Fig. 2 table go (outputs/skills)")
    ap.add_argument("--figures", default=None, help="where the per-skill PNGs go (outputs/figures)")
    ap.add_argument("--no-figures", action="store_true", help="skip the figures")
    ap.add_argument("--seed", type=int, default=None, help="random seed (0)")
    ap.add_argument("--engine", choices=("plain", "lightning"), default=None, help="training loop (plain)")
    ap.add_argument("--log-dir", default=None, help="TensorBoard logs (outputs/lightning_logs)")
    ap.add_argument("--skills", nargs="+", default=None,
                    help="skill config files, or skill names from the library config")
    ap.add_argument("--no-progress", action="store_true", help="no progress bar")
    args = ap.parse_args(argv)

    lib = {}
    cfg_path = args.config or (DEFAULT_LIBRARY if _resolve(DEFAULT_LIBRARY).exists() else None)
    if cfg_path is not None:
        p = _resolve(cfg_path)
        if not p.exists():
            raise FileNotFoundError(f"--config: library config {cfg_path!r} does not exist")
        from tptorch.validation import check_finite_tree, read_yaml

        lib = read_yaml(p, "library config") or {}
        if not isinstance(lib, dict):
            raise ValueError(f"{p}: expected a mapping (skills, demos, out, ...), got {type(lib).__name__}")
        check_finite_tree(lib, str(p))
        allowed = {"skills", "demos", "out", "figures", "seed", "engine", "log_dir"}
        bad = set(lib) - allowed
        if bad:
            raise ValueError(f"{p}: {sorted(bad)[0]}: unknown key; expected one of {sorted(allowed)}")
    defaults = {"demos": None, "out": "outputs/skills", "figures": "outputs/figures", "seed": 0, "engine": "plain",
                "log_dir": "outputs/lightning_logs"}
    s = argparse.Namespace()
    for k, v in defaults.items():
        given = getattr(args, k)
        setattr(s, k, given if given is not None else lib.get(k, v))
    if args.no_figures:
        s.figures = None
    skills = [str(x) for x in lib.get("skills", [])]
    if args.skills:
        by_name = {Path(x).stem: x for x in skills}
        skills = [by_name.get(x, x) for x in args.skills]
    if not skills:
        raise ValueError("skills: no skill configs given; list them under 'skills:' in the library config or "
                         "pass --skills configs/skills/<skill>.yaml ...")
    s.skills = [_resolve(x) for x in skills]
    s.progress = not args.no_progress
    return s


def library(argv: list[str]) -> int:
    s = _library_settings(argv)
    t_start = time.perf_counter()
    from tptorch.figures import fig2_table
    from tptorch.training import train_library

    rows = train_library(s.skills, demos_dir=s.demos, out_dir=s.out, figures_dir=s.figures, seed=s.seed,
                         engine=s.engine, log_dir=s.log_dir, progress=s.progress)
    print(fig2_table(rows), end="")
    print(f"\nwrote {len(rows)} skills and table_fig2.md/.json to {s.out}"
          + (f", figures to {s.figures}" if s.figures else "")
          + f" (engine {s.engine}, {time.perf_counter() - t_start:.1f} s including imports)")
    return 0


USAGE = """usage: train.py {fit,library} ...

Train skills from demonstrations.

subcommands:
  fit        one skill through LightningCLI: train.py fit --config configs/skills/<skill>.yaml [--help]
  library    every skill of the library: train.py library [--config configs/library.yaml] [--help]

Lightning's validate, test and predict do not apply (EM has no such loops): evaluate skills with
plan.py or python -m tptorch.experiments.validate.
"""


def fit_cli(argv: list[str]) -> int:
    from lightning.pytorch.cli import LightningCLI

    from tptorch.training import SkillDataModule, SkillEMModule, config_saver, quiet_lightning

    class FitOnlyCLI(LightningCLI):
        @staticmethod
        def subcommands():
            return {"fit": LightningCLI.subcommands()["fit"]}

    quiet_lightning()
    # args=None lets LightningCLI read sys.argv itself (it warns when given both).
    FitOnlyCLI(SkillEMModule, SkillDataModule, args=None if argv == sys.argv[1:] else argv, seed_everything_default=0,
               save_config_callback=config_saver(), save_config_kwargs={"overwrite": True},
                 trainer_defaults={"enable_checkpointing": False, "num_sanity_val_steps": 0,
                                   "log_every_n_steps": 1, "enable_model_summary": False, "accelerator": "cpu",
                                   "devices": 1})
    return 0


@command("train.py")
def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    import torch

    # Speed, measured on the 2-core dev machine (drop, 10 candidate K, EM to convergence):
    # - EM tensors are small (candidates x K x frames x ~500 samples), so intra-op threads only
    #   add synchronisation; on a loaded machine OpenMP threads waiting on a descheduled peer made
    #   a 0.8 s fit take 63 s with 2 threads. Default: 1 thread (TPTORCH_NUM_THREADS to change).
    # - Responsibilities clamped at exp(-700) times small tangent vectors give subnormal floats,
    #   10-100x slower on x86; flushing them to zero (values below 1e-308 only) took grasp_top
    #   from 15 s to 0.65 s. The flag is per thread: with more threads the workers keep them.
    torch.set_num_threads(num_threads())
    torch.set_flush_denormal(True)
    if not argv or argv[0] in ("-h", "--help"):
        print(USAGE, end="")
        return 0 if argv else 2
    if argv[0] in ("validate", "test", "predict"):
        print(f"train.py: error: {argv[0]!r} does not apply: EM training has no {argv[0]} loop; use "
              "`train.py fit --config ...` or `train.py library`, and evaluate skills with plan.py or "
              "`python -m tptorch.experiments.validate`", file=sys.stderr)
        return 2
    if argv[0] not in ("fit", "library"):
        print(f"train.py: error: unknown subcommand {argv[0]!r}; expected fit or library (train.py --help)", file=sys.stderr)
        return 2
    # Errors (exit 2, one line), Ctrl-C (exit 130): tptorch.cli.command.
    if argv[0] == "library":
        return library(argv[1:])
    return fit_cli(argv)


if __name__ == "__main__":
    raise SystemExit(main())
