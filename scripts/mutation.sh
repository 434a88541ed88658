#!/usr/bin/env bash
# Mutation testing of the numerical core with mutmut (not part of CI; see docs/testing.md).
#
#   bash scripts/mutation.sh                     # the default scope below
#   bash scripts/mutation.sh tptorch/frames.py   # only these files (globs relative to the repo)
#   MUTATION_WORKERS=2 bash scripts/mutation.sh  # two workers (an idle two-core machine): the
#                                                # default 15 % sample in about 45 min
#   MUTATION_SAMPLE=1 bash scripts/mutation.sh   # every mutant (hours)
#   MUTATION_KEEP=1 bash scripts/mutation.sh NAME...   # re-run these mutants in the existing
#                                                # work folder (after adding tests; see below)
#
# Runs in a copy of the working tree (under $MUTATION_DIR, default /tmp/tptorch-mutation), so the
# checkout itself is never mutated. mutmut first runs the selected fast tests once and records
# which tests reach which function; every mutant is then tested only by the tests that reach its
# function (coverage-selected), fastest first, stopping at the first failure (pytest -x), each
# mutant under a CPU-time limit derived from its tests' recorded durations. Niced (19): the
# development machine has two shared cores.
# Lines that only build a message are not mutated (`raise ...Error(...)`, `warnings.warn(...)` and
# lines holding nothing but string literals): a changed word in an error message is not a
# numerical bug, and the messages that matter (field name and fix) have tests of their own.
# Needs the `mutation` extra: pip install -e ".[test,mutation]".
# Results: the score and every surviving mutant are printed and written to
# $MUTATION_DIR/work/mutation-report.txt (survivors with their diffs).
set -euo pipefail
cd "${MUTATION_ROOT:-$(dirname "$0")/..}"  # (MUTATION_ROOT: when running a copy of this script)
ROOT=$PWD
PY=${PYTHON:-$ROOT/.venv/bin/python}
[ -x "$PY" ] || PY=python
MUTMUT=$(dirname "$PY")/mutmut
[ -x "$MUTMUT" ] || MUTMUT=mutmut
DIR=${MUTATION_DIR:-/tmp/tptorch-mutation}
WORKERS=${MUTATION_WORKERS:-1}
# The fast unit and oracle tests that exercise the core directly. Not selected: the command-line
# and training tests (they spawn processes or train the five shipped skills: minutes per mutant),
# and tests that only repeat what these reach faster.
TESTS=${MUTATION_TESTS:-"tests/test_manifolds.py tests/test_gaussian.py tests/test_kernels.py tests/test_frames.py
    tests/test_hsmm.py tests/test_tp_gmm.py tests/test_tp_hsmm.py tests/test_conditions.py tests/test_skill.py
    tests/test_planning.py tests/test_control.py tests/test_data.py tests/test_oracles.py tests/test_mutants.py
    tests/test_rn_frames_gmr.py tests/test_lasa.py tests/test_models_sklearn.py tests/test_planning_batch.py
    tests/test_product_convergence.py tests/test_hsmm_kernels.py tests/test_decision_rule.py tests/test_api.py
    tests/test_backends.py tests/test_nelder_mead.py tests/test_mutants_core.py tests/test_em_kernels.py
    tests/test_reference_floor.py tests/test_default_dtype.py tests/test_mutants_numerics.py tests/test_mutants_planning.py
    tests/test_mutants_models.py"}
NICE=${MUTATION_NICE:-19}
# test paths that do not exist (yet) are left out: pytest would refuse the whole selection
EXISTING=""
for t in $TESTS; do [ -e "${t%%::*}" ] && EXISTING="$EXISTING $t"; done
TESTS=$EXISTING

KEEP=${MUTATION_KEEP:-0}
if [ "$KEEP" = 1 ]; then
    # Re-run named mutants (default: the sample, or all) in the existing work folder against the
    # checkout's current tests (new test files must be in the selection of the first run).
    cd "$DIR/work"
    (cd "$ROOT" && git ls-files -co --exclude-standard -z tests | tar --null -T - -cf -) | tar -xf -
    [ "$#" -gt 0 ] && printf '%s\n' "$@" > rerun.txt
    SCOPE=($(sed -n '/^only_mutate =/,/^do_not_mutate =/p' setup.cfg | sed '1d;$d'))
    TESTS=$(sed -n '/^pytest_add_cli_args_test_selection =/,/^process_isolation/p' setup.cfg | sed '1d;$d' | tr -s ' \n' ' ')
else
    if [ "$#" -gt 0 ]; then
        SCOPE=("$@")
    else
        SCOPE=(tptorch/gaussian.py "tptorch/manifolds/*.py" tptorch/frames.py "tptorch/models/*.py"
               tptorch/skill.py "tptorch/planning/*.py" "tptorch/control/*.py")
    fi

    rm -rf "$DIR"
    mkdir -p "$DIR/work"
    # The working tree as it is (tracked and untracked, not ignored files), without build outputs.
    git ls-files -co --exclude-standard -z | tar --null -T - -cf - | tar -xf - -C "$DIR/work"
    # numba's on-disk cache of the compiled kernels (cache=True), with the sources' mtimes kept: the
    # mutated copy then loads them instead of compiling every kernel once (about 90 s of CPU)
    find tptorch -path '*/__pycache__/*' \( -name '*.nbi' -o -name '*.nbc' \) -print0 | tar --null -T - -cf - | tar -xf - -C "$DIR/work"
    cd "$DIR/work"
    {
        echo "[mutmut]"
        echo "source_paths = tptorch"
        echo "only_mutate ="
        for s in "${SCOPE[@]}"; do echo "    $s"; done
        # numba-compiled twins and import-time glue are not mutated (mutmut skips decorated functions).
        echo "do_not_mutate ="
        echo "    tptorch/_kernels.py"
        echo "    */__init__.py"
        # message-only lines (see the header)
        echo "do_not_mutate_patterns ="
        echo '    ^\s*raise\s+\w+(Error|Exception|Warning)\('
        echo '    warnings\.warn\('
        echo '    ^\s*(f|r|rf|fr)?"[^"]*"[\s),]*$'
        echo "also_copy ="
        echo "    assets"
        echo "    configs"
        echo "    plan.py"
        echo "    train.py"
        echo "    benchmarks"
        echo "    examples"
        printf 'pytest_add_cli_args =\n    -m\n    not slow\n    -p\n    no:cacheprovider\n    -p\n    mutation_order\n'

        echo "pytest_add_cli_args_test_selection ="
        for t in $TESTS; do echo "    $t"; done
        echo "process_isolation = forkserver"
        # Limits per mutant: 2 x multiplier x (recorded test time + constant) CPU seconds, half that
        # wall-clock. The constant covers pytest's start and fixture setup (not in the recorded
        # times): with 5 s, mutants whose tests need a 2-3 s fixture timed out on a loaded machine.
        echo "timeout_multiplier = 3.0"
        echo "timeout_constant = 20.0"
    } > setup.cfg
fi
mkdir -p "$DIR/site"
# An editable install of tptorch (pip install -e) shadows the mutated copy in mutmut's processes:
# drop its import finder there, so that `import tptorch` finds mutants/tptorch.
cat > "$DIR/site/sitecustomize.py" <<'PYEOF'
import sys
sys.meta_path[:] = [f for f in sys.meta_path if "Editable" not in getattr(f, "__name__", type(f).__name__)]
PYEOF
# Fastest tests first, so that with -x a mutant is usually killed by its cheapest test.
cat > "$DIR/site/mutation_order.py" <<'PYEOF'
"""Written by scripts/mutation.sh into its work folder (loaded with -p); never part of the tests.

1. Fixture cache. In mutmut's fork server (its warm-up collection, unmutated code) every
   expensive module- or session-scoped fixture without arguments (training skills: seconds) is
   computed once, and the mutmut functions it reaches are recorded (a profile hook sees their
   `..__mutmut_orig` code). A forked test run for mutant M then takes the fixture's value from
   the fork server, unless M's function is one the fixture reached: the fixture's code never
   runs M's mutation, so it would compute the very same value. A mutant in training code gets
   the fixture trained afresh, with the mutation.
2. Cheapest test first: each mutant's tests sorted by their recorded duration plus the recorded
   cost of the fixtures the run would have to compute (with -x a mutant is usually killed by
   its cheapest test).
3. CPU seconds of each forked test run's phases (fork + pytest start, collection, fixture
   setup, test calls, total) appended to mutants/mutant-cpu.jsonl (docs/testing.md)."""
import gc
import inspect
import json
import os
import sys
import time

import pytest

CACHE = {}  # (fixture baseid, name) -> (value, mutmut functions reached while computing it)
COST_FILE = "fixture-costs.json"  # written by the stats and clean runs (cwd: mutants/)
MODULES_FILE = "preload-modules.txt"  # every module those runs imported
MIN_COST = 0.05  # CPU seconds: cheaper fixtures are computed in each run as usual
_t = {}
_cost = {}


def _mutant():
    return os.environ.get("MUTANT_UNDER_TEST", "")


def _function(mutant):
    return mutant.rsplit("__mutmut_", 1)[0]


def _load(name):
    try:
        with open(os.path.join("mutants", name) if os.path.isdir("mutants") else name) as f:
            return json.load(f)
    except (OSError, ValueError):
        return None


def pytest_configure(config):
    _t.clear()
    _t.update(start=time.process_time(), setup=0.0, call=0.0, teardown=0.0, tests=0, cached=0)


def _cached_for_this_run(fixturedef):
    hit = CACHE.get((fixturedef.baseid, fixturedef.argname))
    m = _mutant()
    if hit is None or not m or m in ("stats", "fail", "mutant_generation") or _function(m) in hit[1]:
        return None
    return hit


@pytest.hookimpl(tryfirst=True)
def pytest_fixture_setup(fixturedef, request):
    hit = _cached_for_this_run(fixturedef)
    if hit is None:
        return None
    _t["cached"] = _t.get("cached", 0) + 1
    fixturedef.cached_result = (hit[0], fixturedef.cache_key(request), None)
    return hit[0]


@pytest.hookimpl(hookwrapper=True, specname="pytest_fixture_setup")
def pytest_fixture_setup_timing(fixturedef, request):  # (pytest registers only pytest_* names)
    t = time.process_time()
    yield
    if _mutant() in ("stats", ""):  # mutmut's stats run and its clean run (unmutated code)
        key = f"{fixturedef.baseid}::{fixturedef.argname}"
        _cost[key] = max(_cost.get(key, 0.0), time.process_time() - t)


def _fixture_cost(item, costs):
    total = 0.0
    for name, defs in item._fixtureinfo.name2fixturedefs.items():
        if defs and _cached_for_this_run(defs[-1]) is None:
            total += costs.get(f"{defs[-1].baseid}::{name}", 0.0)
    return total


def pytest_collection_modifyitems(session, config, items):
    stats = _load("mutmut-stats.json")
    if not stats or "duration_by_test" not in stats:
        return
    duration, costs = stats["duration_by_test"], _load(COST_FILE) or {}
    items.sort(key=lambda item: duration.get(item.nodeid, duration.get("mutants/" + item.nodeid, 1e9))
               + _fixture_cost(item, costs))


def _fill_cache(session):
    if os.environ.get("MUTATION_FIXTURE_CACHE", "1") == "0":  # off: every run computes its fixtures
        return
    costs = _load(COST_FILE) or {}
    seen = set()
    for item in session.items:
        for name, defs in item._fixtureinfo.name2fixturedefs.items():
            fd = defs[-1] if defs else None
            if fd is None or (fd.baseid, name) in seen:
                continue
            seen.add((fd.baseid, name))
            if (fd.scope not in ("module", "session") or fd.argnames or fd.params is not None
                    or inspect.isgeneratorfunction(fd.func) or inspect.iscoroutinefunction(fd.func)
                    or costs.get(f"{fd.baseid}::{name}", 0.0) < MIN_COST):
                continue
            reached = set()

            def profile(frame, event, arg):
                if event == "call" and frame.f_code.co_name.endswith("__mutmut_orig"):
                    reached.add(f"{frame.f_globals.get('__name__', '')}.{frame.f_code.co_name[:-len('__mutmut_orig')]}")

            sys.setprofile(profile)
            try:
                value = fd.func()
            except Exception:
                continue
            finally:
                sys.setprofile(None)
            CACHE[(fd.baseid, name)] = (value, frozenset(reached))


def pytest_collection_finish(session):
    _t["collected"] = time.process_time()
    _t["items"] = len(session.items)
    # mutmut's fork-server warm-up is the only run with `--collect-only -qqq` and no mutant
    if session.config.option.collectonly and session.config.option.verbose <= -3 and _mutant() == "":
        _preload()
        _fill_cache(session)
        gc.freeze()  # the forked runs' garbage collections skip everything loaded so far


def _preload():
    """Imports, in the fork server, every module the stats and clean runs imported: tests import
    much lazily (scipy, scikit-learn; torch.testing.assert_close imports torch.distributed.tensor
    and sympy on its first call: about 1.5 s), and every forked run would repeat it."""
    import importlib

    try:
        names = open(MODULES_FILE).read().split()
    except OSError:
        return
    for name in names:
        if name not in sys.modules:
            try:
                importlib.import_module(name)
            except BaseException:  # best effort: a module that fails here is imported as before
                pass


def pytest_runtest_logreport(report):
    _t[report.when] = _t.get(report.when, 0.0) + report.duration
    if report.when == "call":
        _t["tests"] += 1


def pytest_unconfigure(config):
    name = _mutant()
    if name in ("stats", ""):
        try:
            old = set(open(MODULES_FILE).read().split())
        except OSError:
            old = set()
        mods = old | {m for m in list(sys.modules) if not m.startswith(("tests.", "test_", "__main__"))
                      and " " not in m}
        with open(MODULES_FILE, "w") as f:
            f.write("\n".join(sorted(mods)) + "\n")
    if name in ("stats", "") and _cost:
        costs = _load(COST_FILE) or {}
        for k, v in _cost.items():
            costs[k] = max(costs.get(k, 0.0), v)
        with open(COST_FILE, "w") as f:
            json.dump(costs, f, indent=0, sort_keys=True)
    if not name or name in ("stats", "fail", "mutant_generation") or "start" not in _t:
        return
    _t["end"] = time.process_time()
    try:
        with open("mutant-cpu.jsonl", "a") as f:
            f.write(json.dumps(dict(_t, mutant=name)) + "\n")
    except OSError:
        pass
PYEOF
# The compiled kernels (numba, cache=True) take seconds to load in a fresh process: load them
# once in mutmut's fork server (it imports tests/conftest.py), not in every forked test run.
cat > "$DIR/site/mutation_warm.py" <<'PYEOF'
"""Loads tptorch's compiled (numba, cache=True) kernels once in mutmut's fork server, so that the
forked test processes do not each load them from the cache (seconds per mutant). Written by
scripts/mutation.sh into its work folder; never part of the tests."""
import os

if os.environ.get("MUTANT_UNDER_TEST", "") != "stats":
    try:
        import numpy as np
        import torch

        from tptorch.frames import Frame
        from tptorch.gaussian import Gaussian, product
        from tptorch.manifolds import ROBOT
        from tptorch.models import hsmm
        from tptorch.models.hsmm import HSMMDynamics

        g = torch.Generator().manual_seed(0)
        mu = ROBOT.exp(ROBOT.identity((3, 2)), 0.1 * torch.randn(3, 2, 7, generator=g, dtype=torch.float64))
        A = torch.randn(3, 2, 7, 7, generator=g, dtype=torch.float64)
        gs = Gaussian(ROBOT, mu, A @ A.transpose(-1, -2) + torch.eye(7, dtype=torch.float64))
        p = product(gs[0], gs[1], gs[2])
        Frame.identity((2,)).apply_gaussian(p)
        p.log_prob(mu)
        dyn = HSMMDynamics.from_probabilities(np.array([0.6, 0.4]), np.array([[0.0, 1.0], [1.0, 0.0]]),
                                              np.array([2.0, 3.0]), np.array([1.0, 1.0]))
        em = torch.randn(6, 2, generator=g, dtype=torch.float64)
        hsmm.forward_log(dyn, em)
        hsmm.log_likelihood(dyn, em)
        hsmm.viterbi(dyn, em)
        hsmm.most_likely_states(dyn, 6)
    except Exception:  # best effort: a failure here only costs speed
        pass
PYEOF
export PYTHONPATH=$DIR/site TPTORCH_NUM_THREADS=1 OMP_NUM_THREADS=1 MKL_NUM_THREADS=1
# pytest plugins the selected tests do not use, off in every run (fewer hooks per test; in the
# environment, not in setup.cfg, so that changing them does not invalidate mutmut's stats)
export PYTEST_ADDOPTS="${MUTATION_PYTEST_ADDOPTS--p no:hypothesispytest -p no:platformdirs -p no:doctest -p no:junitxml -p no:pastebin -p no:legacypath -p no:faulthandler -p no:stepwise -p no:logging -p no:setuponly -p no:setupplan}"
# (the work copy's conftest only; the checkout's tests are untouched)
grep -q mutation_warm tests/conftest.py || printf '\nimport mutation_warm  # noqa: F401,E402 (scripts/mutation.sh)\n' >> tests/conftest.py
start=$(date +%s)
# Default: a 15 % sample of each file (about 1800 of the core's 12 300 mutants): about 45 min
# with MUTATION_WORKERS=2 on an idle two-core machine, estimated from the CPU seconds per mutant
# measured here (docs/testing.md). MUTATION_SAMPLE=1: every mutant (about 4-5 hours).
SAMPLE=${MUTATION_SAMPLE:-0.15}
SEED=${MUTATION_SEED:-0}
if [ "$KEEP" = 1 ]; then
    SAMPLE=1
    [ -e sample-info.txt ] && read -r SAMPLE SEED < sample-info.txt
fi
if [ "$SAMPLE" = 1 ]; then
    if [ "$KEEP" = 1 ] && [ "$#" -gt 0 ]; then
        xargs -s 1000000 -a rerun.txt nice -n "$NICE" "$MUTMUT" run --max-children "$WORKERS" > mutmut-run.log 2>&1 || true
    else
        nice -n "$NICE" "$MUTMUT" run --max-children "$WORKERS" > mutmut-run.log 2>&1 || true
    fi
    tail -5 mutmut-run.log
else
    # A seeded random sample of each file's mutants (a fraction SAMPLE, at least one per file):
    # generate all mutants (quick), pick the names, let mutmut test only those.
    [ "$KEEP" = 1 ] || nice -n "$NICE" "$PY" - "$SAMPLE" "$SEED" > sample.txt <<'PYEOF'
import contextlib, glob, io, json, math, os, random, sys
from mutmut.__main__ import create_mutants
from mutmut.utils.file_utils import copy_src_dir, setup_source_paths
os.makedirs("mutants", exist_ok=True)
with contextlib.redirect_stdout(io.StringIO()):
    copy_src_dir()
    setup_source_paths()
    create_mutants(2)
frac, seed = float(sys.argv[1]), int(sys.argv[2])
for f in sorted(glob.glob("mutants/**/*.py.meta", recursive=True)):
    names = sorted(json.load(open(f))["exit_code_by_key"])
    for n in sorted(random.Random(f"{seed}:{f}").sample(names, max(1, math.ceil(frac * len(names))))):
        print(n)
PYEOF
    [ "$KEEP" = 1 ] || echo "$SAMPLE $SEED" > sample-info.txt
    echo "sampled $(wc -l < sample.txt) mutants (fraction $SAMPLE, seed $SEED)"
    NAMES=sample.txt
    [ "$KEEP" = 1 ] && [ "$#" -gt 0 ] && NAMES=rerun.txt
    xargs -s 1000000 -a "$NAMES" nice -n "$NICE" "$MUTMUT" run --max-children "$WORKERS" > mutmut-run.log 2>&1 || true
    tail -5 mutmut-run.log
fi
end=$(date +%s)
# CPU seconds of all child processes (mutmut, its fork server and workers): with the wall time
# this says what an idle machine would take.
times > times.txt  # (not in a pipe: a subshell would report its own times)
cpu=$(tail -1 times.txt | awk '{for (i = 1; i <= 2; i++) {split($i, a, /[ms]/); s += a[1] * 60 + a[2]} printf "%.0f", s}')
{
    echo "CPU time of the run (user + system, all processes): $cpu s"
    [ "$SAMPLE" = 1 ] || echo "sample: fraction $SAMPLE, seed $SEED, $(wc -l < sample.txt) mutants"
    echo "scope: ${SCOPE[*]}"
    echo "tests: $TESTS" | tr -s ' \n' ' '
    echo
    echo "wall time: $((end - start)) s"
    # Per-mutant results from mutmut's own records (mutants/**/*.meta): counts per file, then
    # every survivor and every mutant no selected test reaches, with its diff.
    EQUIVALENT_FILE="$ROOT/scripts/mutation-equivalent.txt" "$PY" - <<'PYEOF'
import collections, glob, json, os
# a test process that crashes (SIGABRT -6, SIGSEGV -11: e.g. a compiled kernel writing past a buffer the
# mutant made too small) fails its tests: killed
names = {0: "survived", 1: "killed", 3: "killed", -6: "killed", -11: "killed", 33: "no tests", 5: "no tests", None: "not checked",
         36: "timeout", 24: "timeout", -24: "timeout", 152: "timeout", 255: "timeout"}
result, per_file = {}, collections.defaultdict(collections.Counter)
for f in sorted(glob.glob("mutants/**/*.py.meta", recursive=True)):
    for k, v in json.load(open(f))["exit_code_by_key"].items():
        result[k] = names.get(v, f"exit {v}")
        per_file[f[len("mutants/"):-len(".meta")]][result[k]] += 1
for f, c in per_file.items():
    print(f"{f}: {sum(c.values())} mutants, " + ", ".join(f"{k} {c[k]}" for k in sorted(c)))
count = collections.Counter(result.values())
print("all: " + ", ".join(f"{k} {count[k]}" for k in sorted(count)))
tested = len(result) - count["not checked"]
print(f"score (killed + timeout) / checked: {(count['killed'] + count['timeout']) / max(tested, 1):.1%}")
# Survivors explained as equivalent (scripts/mutation-equivalent.txt: '# class: ...' headings, one
# mutant name per line) leave the denominator; a listed mutant that a test kills is reported.
equivalent, cls = {}, "unclassified"
try:
    for line in open(os.environ["EQUIVALENT_FILE"]):
        line = line.strip()
        if line.startswith("# class:"):
            cls = line[len("# class:"):].split("—")[0].strip()
        elif line and not line.startswith("#"):
            equivalent[line.split()[0]] = cls
except OSError:
    pass
eq = {k: c for k, c in equivalent.items() if result.get(k) == "survived"}
stale = sorted(k for k in equivalent if result.get(k) in ("killed", "timeout"))
if eq:
    print(f"equivalent survivors (scripts/mutation-equivalent.txt): {len(eq)}: "
          + ", ".join(f"{c} {n}" for c, n in sorted(collections.Counter(eq.values()).items())))
    print(f"score over non-equivalent mutants: {(count['killed'] + count['timeout']) / max(tested - len(eq), 1):.1%}"
          f" ({count['survived'] - len(eq)} non-equivalent survivors, {count['no tests']} without tests)")
if stale:
    print(f"listed as equivalent but killed (remove from the list): {' '.join(stale)}")
open("mutants-to-show.txt", "w").write("".join(k + "\n" for k, v in result.items() if v in ("survived", "no tests") and k not in eq))
PYEOF
    echo
    echo "== surviving mutants (not listed as equivalent) and mutants without tests (with diffs) =="
    while read -r m; do
        [ -n "$m" ] || continue
        echo "--- $m"
        "$MUTMUT" show "$m" 2>/dev/null | grep '^[-+][^-+]' || true
    done < mutants-to-show.txt
} > mutation-report.txt
grep -m1 -n "== surviving" mutation-report.txt >/dev/null && sed '/== surviving/q' mutation-report.txt
echo "full report: $DIR/work/mutation-report.txt"
