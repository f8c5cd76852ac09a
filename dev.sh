#!/usr/bin/env bash
# One entry point for a fresh machine: creates ./.venv, installs nemopose and its
# dependencies into it (once), then runs the requested job.
#   bash dev.sh demo [demo options]   the main job on the embedded synthetic benchmark
#   bash dev.sh test [pytest options] the test suite
#   bash dev.sh bench                 the benchmarks (JSON on stdout)
set -euo pipefail
cd "$(dirname "$0")"
PY=${PYTHON:-python3}
if [ ! -x .venv/bin/python ] || ! .venv/bin/python -c "import nemopose, pytest" 2>/dev/null; then
    "$PY" -m venv .venv
    .venv/bin/python -m pip install --quiet --upgrade pip
    .venv/bin/python -m pip install --quiet -e ".[test]"
fi
job=${1:-help}
shift || true
case "$job" in
    demo) exec .venv/bin/nemopose demo "$@" ;;
    test) exec .venv/bin/python -m pytest "$@" ;;
    bench) for b in benchmarks/*.py; do .venv/bin/python "$b"; done ;;
    *) echo "usage: bash dev.sh demo|test|bench [options]" >&2; exit 2 ;;
esac
