#!/usr/bin/env bash
# Create (or reuse) the project's virtual environment and install torchspline with its extras.
# torch is installed first at an exact version (TORCH_SPEC, default torch==2.13.0, the CPU build
# this project's machines keep on disk); pyproject.toml's wider range is then already satisfied,
# so pip never resolves an unpinned torch to a newer multi-GB CUDA build.
set -euo pipefail
cd "$(dirname "$0")/.."
VENV="${TORCHSPLINE_VENV:-.venv}"
TORCH_SPEC="${TORCH_SPEC:-torch==2.13.0}"
PYTHON="${PYTHON:-python3}"

if [ ! -x "$VENV/bin/python" ]; then
    "$PYTHON" -m venv "$VENV"
fi
stamp="$VENV/.torchspline-installed"
want="$(cat pyproject.toml scripts/setup_env.sh | sha256sum | cut -d' ' -f1) $TORCH_SPEC"
if [ "$(cat "$stamp" 2>/dev/null)" != "$want" ]; then
    "$VENV/bin/python" -m pip install --quiet --disable-pip-version-check "$TORCH_SPEC"
    "$VENV/bin/python" -m pip install --quiet --disable-pip-version-check -e ".[test,plot,docs,lint]"
    echo "$want" > "$stamp"
fi
