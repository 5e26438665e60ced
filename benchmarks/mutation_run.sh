#!/usr/bin/env bash
# Mutation testing with mutmut (issue 20): not part of `make test` / CI, it takes tens of minutes.
#
#   make mutate                                      # the verifier core: bounds.py and relax.py
#   benchmarks/mutation_run.sh 'nldpc.certificates.local.*' 'nldpc.training.loss.*'
#   benchmarks/mutation_run.sh 'nldpc.certificates.*'   # everything configured (hours on 2 cores)
#
# Which files are mutated and which fast test subset runs is configured in pyproject.toml
# ([tool.mutmut]); each mutant runs only the tests of that subset that call the mutated function.
# Needs the `mutation` extra: pip install -e '.[mutation]'. Mutants and results live in mutants/
# (ignored by git; delete it after changing the tests so that the stats are collected again).
# The survivors are listed at the end; tests/MUTANTS.md keeps each one's verdict (killed by which
# test, or why it is equivalent).
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-.venv/bin/python}
MUTMUT=${MUTMUT:-$(dirname "$PY")/mutmut}
if [ ! -x "$MUTMUT" ]; then
    echo "mutmut not found at $MUTMUT: pip install -e '.[mutation]' (or set MUTMUT=/path/to/mutmut)" >&2
    exit 2
fi
export OMP_NUM_THREADS=1 MKL_NUM_THREADS=1
[ $# -gt 0 ] || set -- 'nldpc.certificates.bounds.*' 'nldpc.certificates.relax.*'
"$MUTMUT" run --max-children "${JOBS:-2}" "$@" || true
echo "survivors (mutmut show NAME prints the diff):"
"$MUTMUT" results | grep -E ': (survived|timeout|suspicious|no tests)' | grep -F -f <(printf '%s\n' "$@" | sed 's/\*.*//') || true
