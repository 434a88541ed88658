#!/usr/bin/env bash
# Mutation testing of the numerical core with mutmut (not part of CI; see docs/testing.md).
#
#   bash scripts/mutation.sh                     # the default scope below
#   bash scripts/mutation.sh tptorch/frames.py   # only these files (globs relative to the repo)
#
# Runs in a copy of the working tree (under $MUTATION_DIR, default /tmp/tptorch-mutation), so the
# checkout itself is never mutated. mutmut first runs the fast suite once and records which tests
# reach which function; every mutant is then tested only by the fast tests that reach its function
# (coverage-selected). One worker, niced: the development machine has two shared cores.
# Needs the `mutation` extra: pip install -e ".[test,mutation]".
# Results: the score and every surviving mutant are printed and written to
# $MUTATION_DIR/work/mutation-report.txt (survivors with their diffs).
set -euo pipefail
cd "$(dirname "$0")/.."
ROOT=$PWD
PY=${PYTHON:-$ROOT/.venv/bin/python}
[ -x "$PY" ] || PY=python
MUTMUT=$(dirname "$PY")/mutmut
[ -x "$MUTMUT" ] || MUTMUT=mutmut
DIR=${MUTATION_DIR:-/tmp/tptorch-mutation}
WORKERS=${MUTATION_WORKERS:-1}
TESTS=${MUTATION_TESTS:-"tests/test_manifolds.py tests/test_gaussian.py tests/test_kernels.py tests/test_frames.py
    tests/test_hsmm.py tests/test_tp_gmm.py tests/test_tp_hsmm.py tests/test_conditions.py tests/test_skill.py
    tests/test_planning.py tests/test_control.py tests/test_data.py tests/test_oracles.py tests/test_mutants.py"}
NICE=${MUTATION_NICE:-15}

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
    echo "also_copy ="
    echo "    assets"
    echo "    configs"
    echo "    plan.py"
    echo "    train.py"
    echo "    benchmarks"
    printf 'pytest_add_cli_args =\n    -m\n    not slow\n    -p\n    no:cacheprovider\n'

    # The fast unit and oracle tests (command-line and training tests spawn processes: minutes).
    echo "pytest_add_cli_args_test_selection ="
    for t in $TESTS; do echo "    $t"; done
    echo "process_isolation = forkserver"
    echo "timeout_multiplier = 5.0"
    echo "timeout_constant = 20.0"
} > setup.cfg
# An editable install of tptorch (pip install -e) shadows the mutated copy in mutmut's processes:
# drop its import finder there, so that `import tptorch` finds mutants/tptorch.
mkdir -p "$DIR/site"
cat > "$DIR/site/sitecustomize.py" <<'PYEOF'
import sys
sys.meta_path[:] = [f for f in sys.meta_path if "Editable" not in getattr(f, "__name__", type(f).__name__)]
PYEOF
export PYTHONPATH=$DIR/site TPTORCH_NUM_THREADS=1 OMP_NUM_THREADS=1 MKL_NUM_THREADS=1
start=$(date +%s)
nice -n "$NICE" "$MUTMUT" run --max-children "$WORKERS" || true
end=$(date +%s)
{
    echo "scope: ${SCOPE[*]}"
    echo "tests: $TESTS" | tr -s ' \n' ' '
    echo
    echo "wall time: $((end - start)) s"
    # Per-mutant results from mutmut's own records (mutants/**/*.meta): counts, then every
    # survivor and every mutant no selected test reaches, with its diff.
    "$PY" - <<'PYEOF'
import collections, glob, json
names = {0: "survived", 1: "killed", 3: "killed", 33: "no tests", 5: "no tests", None: "not checked",
         36: "timeout", 24: "timeout", -24: "timeout", 152: "timeout", 255: "timeout"}
result = {}
for f in sorted(glob.glob("mutants/**/*.py.meta", recursive=True)):
    for k, v in json.load(open(f))["exit_code_by_key"].items():
        result[k] = names.get(v, f"exit {v}")
count = collections.Counter(result.values())
for k in sorted(count):
    print(f"{k}: {count[k]}")
tested = len(result) - count["not checked"]
print(f"score (killed + timeout) / checked: {(count['killed'] + count['timeout']) / max(tested, 1):.1%}")
open("mutants-to-show.txt", "w").write("\n".join(k for k, v in result.items() if v in ("survived", "no tests")))
PYEOF
    echo
    echo "== surviving mutants and mutants without tests (with diffs) =="
    while read -r m; do
        [ -n "$m" ] || continue
        echo "--- $m"
        "$MUTMUT" show "$m" 2>/dev/null | grep '^[-+][^-+]' || true
    done < mutants-to-show.txt
} > mutation-report.txt
head -12 mutation-report.txt
echo "full report: $DIR/work/mutation-report.txt"
