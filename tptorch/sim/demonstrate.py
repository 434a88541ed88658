"""Command line: generate demonstrations with the scripted demonstrator.

    python -m tptorch.sim.demonstrate --skill grasp_top --num 9 --seed 0 --out assets/demos
    python -m tptorch.sim.demonstrate --all --seed 0 --out assets/demos
    python -m tptorch.sim.demonstrate --skill grasp_top --num 3 --seed 1 --out /tmp/d --object-pose 0.5,0.0,0.01,0.3

Writes ``<out>/<skill>.npz`` (``tptorch.data.save``, atomic); with ``--all`` also
``<out>/generation.json``: per skill the attempts made, those discarded (failed, or pressing on
something above ``success.max_contact_force``) and the kept demonstrations' peak contact forces.
``--num`` with ``--all`` records that many of every skill. A bad argument is one line ``python -m
tptorch.sim.demonstrate: error: ...`` and exit status 2; when the attempts run out before the
requested number succeeded, the same one line with exit status 1; Ctrl-C exits with 130 (a
skill's file is written only when all its demonstrations are recorded).
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

from ..cli import ArgumentParser, command, one_line
from ..data import save
from ..validation import write_json
from .demonstrator import DEFAULT_COUNTS, Demonstrator
from .env import SimEnv
from .success import SKILLS


PROG = "python -m tptorch.sim.demonstrate"


class DemonstrationError(RuntimeError):
    pass


def generate(skill: str, num: int, seed: int, env: SimEnv, object_pose=None, log=None, stats: dict | None = None) -> list:
    """``num`` successful demonstrations of ``skill``; raises :class:`DemonstrationError` if the
    attempt budget (``demonstrator.max_attempts_factor`` × num) runs out.

    A demonstration must be a *safe* success: an attempt whose robot pressed on anything but the
    box with its fingers above ``success.max_contact_force`` is discarded like any other failed
    attempt. ``stats`` (a dict, filled in) counts the attempts, the discarded ones and, of those,
    the ones discarded for pressing (``discarded_pressing``), with each kept demonstration's peak
    contact force (N)."""
    if skill not in SKILLS:
        raise ValueError(f"skill: unknown skill {skill!r}; expected one of {list(SKILLS)}")
    if num < 1:
        raise ValueError(f"num: expected a positive number of demonstrations, got {num}")
    if object_pose is not None and skill in ("insert", "drop"):
        raise ValueError(f"object-pose: {skill} starts with the box in the hand; --object-pose applies to grasp_top, grasp_side and translate (d)")
    dm = Demonstrator(env)
    budget = int(env.config["demonstrator"]["max_attempts_factor"]) * num
    demos, failures = [], []
    st = stats if stats is not None else {}
    st.update(skill=skill, attempts=0, discarded=0, discarded_pressing=0, peak_contact_force=[])
    for k in range(budget):
        demo, outcome, _ = dm.attempt(skill, seed, k, object_pose=object_pose)
        st["attempts"] += 1
        if log:
            log(f"{skill} attempt {k}: {'ok' if demo is not None else 'failed'} - {outcome.reason}")
        if demo is None:
            failures.append(outcome.reason)
            st["discarded"] += 1
            st["discarded_pressing"] += int(outcome.collision)
        else:
            demos.append(demo)
            st["peak_contact_force"].append(round(float(outcome.peak_contact_force), 3))
            if len(demos) == num:
                return demos
    last = failures[-1] if failures else "no attempt made"
    raise DemonstrationError(
        f"{skill}: only {len(demos)} of {num} demonstrations succeeded in {budget} attempts "
        f"(last failure: {last})"
    )


def _parse_pose(text: str):
    try:
        vals = [float(v) for v in text.split(",")]
    except ValueError:
        raise ValueError(f"object-pose: expected x,y,z[,yaw] numbers, got {text!r}") from None
    if len(vals) not in (3, 4):
        raise ValueError(f"object-pose: expected 3 or 4 comma-separated numbers x,y,z[,yaw], got {len(vals)} in {text!r}")
    return vals if len(vals) == 4 else vals + [0.0]


@command(PROG)
def main(argv=None) -> int:
    ap = ArgumentParser(prog=PROG, description=__doc__.split("\n\n")[0])
    g = ap.add_mutually_exclusive_group(required=True)
    g.add_argument("--skill", help=f"one of {', '.join(SKILLS)}")
    g.add_argument("--all", action="store_true", help="the default set: " + ", ".join(f"{k} {v}" for k, v in DEFAULT_COUNTS.items()))
    ap.add_argument("--num", type=int, default=None, help="number of demonstrations, per skill with --all (default: the skill's default count)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", required=True, help="output directory")
    ap.add_argument("--object-pose", default=None, help="x,y,z[,yaw]: box pose for grasps, destination d for translate")
    ap.add_argument("--config", default=None, help="scene YAML (default: built-in = configs/scene.yaml)")
    ap.add_argument("--gui", action="store_true", help="show the PyBullet window")
    ap.add_argument("--snapshot", action="store_true", help="save a PNG of each skill's last demonstration's end")
    ap.add_argument("--quiet", action="store_true")
    args = ap.parse_args(argv)
    log = None if args.quiet else (lambda m: print(m, file=sys.stderr, flush=True))
    try:
        if args.skill is not None and args.skill not in SKILLS:
            raise ValueError(f"skill: unknown skill {args.skill!r}; expected one of {', '.join(SKILLS)}")
        pose = _parse_pose(args.object_pose) if args.object_pose else None
        if args.all and pose is not None:
            raise ValueError("object-pose: not allowed with --all")
        if args.num is not None and args.num < 1:
            raise ValueError(f"--num: expected a positive number of demonstrations, got {args.num}")
        if args.all:
            jobs = [(k, v if args.num is None else args.num) for k, v in DEFAULT_COUNTS.items()]
        else:
            jobs = [(args.skill, DEFAULT_COUNTS[args.skill] if args.num is None else args.num)]
        env = SimEnv(args.config, gui=args.gui, seed=args.seed)
        out = Path(args.out)
        report = {"seed": args.seed, "max_contact_force": float(env.config["success"]["max_contact_force"]), "skills": {}}
        for skill, num in jobs:
            t0 = time.perf_counter()
            stats: dict = {}
            demos = generate(skill, num, args.seed, env, object_pose=pose, log=log, stats=stats)
            path = save(out / f"{skill}.npz", demos)
            report["skills"][skill] = stats
            if args.snapshot:
                env.snapshot(out / f"{skill}.png")
            if log:
                log(f"{skill}: wrote {len(demos)} demonstrations to {path} in {time.perf_counter() - t0:.1f} s; "
                    f"{stats['discarded']} of {stats['attempts']} attempts discarded, {stats['discarded_pressing']} "
                    f"of them for pressing above {report['max_contact_force']:g} N; peak contact force of the kept "
                    f"ones {max(stats['peak_contact_force']):.1f} N")
        if args.all:
            # What was thrown away, and how hard the kept demonstrations pressed (JSON).
            write_json(out / "generation.json", report, indent=1)
        env.close()
    except DemonstrationError as exc:  # the attempts ran out: not a user error
        print(f"{PROG}: error: {one_line(exc)}", file=sys.stderr)
        return 1
    # User errors (exit 2) and Ctrl-C (130): tptorch.cli.command.
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
