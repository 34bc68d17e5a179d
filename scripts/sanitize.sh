#!/usr/bin/env bash
# The native kernels built with AddressSanitizer and UndefinedBehaviorSanitizer, and the tests that
# drive them with bad sizes run against that build:
#
#   bash scripts/sanitize.sh [pytest args]      # default: the operator bounds, native and normal-equation tests
#
# The instrumented build goes to a copy of the clone (mktemp, or TORCHSPLINE_SANITIZE_DIR), so the
# clone's own extension is untouched. libstdc++ is preloaded after libasan: otherwise ASan aborts at
# the first C++ exception it cannot intercept (the operators report bad input by throwing).
# Needs the project's .venv (bash run.sh test sets it up) and gcc. Takes about 4 minutes on 2 cores.
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
PY="$ROOT/.venv/bin/python"
COPY="${TORCHSPLINE_SANITIZE_DIR:-$(mktemp -d)/torchspline-sanitize}"
mkdir -p "$COPY"
tar -C "$ROOT" --exclude=./.venv --exclude=./.venv-latest --exclude=./.git --exclude=./out --exclude=./build \
    --exclude='./torchspline/*.so' -cf - . | tar -C "$COPY" -xf -
cd "$COPY"
TORCHSPLINE_SANITIZE=address,undefined "$PY" setup.py build_ext --inplace > build.log 2>&1 ||
    { tail -20 build.log >&2; exit 1; }
[ $# -gt 0 ] || set -- -q tests/reliability/test_native_bounds.py tests/splines/test_native.py tests/estimation/test_normal_equations.py
LD_PRELOAD="$(gcc -print-file-name=libasan.so) $(gcc -print-file-name=libstdc++.so)" \
    ASAN_OPTIONS=detect_leaks=0 UBSAN_OPTIONS=halt_on_error=1:print_stacktrace=1 PYTHONPATH="$COPY" \
    "$PY" -m pytest -p no:cacheprovider "$@"
