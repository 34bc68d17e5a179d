#!/usr/bin/env bash
# The project's two entry points; each sets up .venv on first use (scripts/setup_env.sh).
#   bash run.sh demo [args]   — the main job: a random SO(3)×R³ trajectory, evaluated and plotted
#   bash run.sh test [args]   — the test suite (pytest)
#   bash run.sh bench [args]  — the speed benchmark (benchmarks/speed.py; --quick for < 1 min)
set -euo pipefail
cd "$(dirname "$0")"
bash scripts/setup_env.sh
PY="${TORCHSPLINE_VENV:-.venv}/bin/python"
cmd="${1:-}"
shift || true
case "$cmd" in
    demo) exec "$PY" -m torchspline.demo "$@" ;;
    test) exec "$PY" -m pytest "$@" ;;
    bench) exec "$PY" -m benchmarks.speed "$@" ;;
    *) echo "usage: bash run.sh {demo|test|bench} [args...]" >&2; exit 2 ;;
esac
