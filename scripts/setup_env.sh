#!/usr/bin/env bash
# Create (or reuse) the project's virtual environment and install torchspline with its extras, at
# the exact versions of constraints.txt (the versions the suite last passed with; `bash run.sh lock`
# regenerates it). pyproject.toml keeps the wider ranges a user's own environment may have.
#
# torch is installed first at an exact version (TORCH_SPEC, default torch==2.13.0, the CPU build
# this project's machines keep on disk); pyproject.toml's range is then already satisfied, so pip
# never resolves torch to a newer multi-GB CUDA build. constraints.txt leaves torch out for that.
#
# Environment: TORCHSPLINE_VENV (default .venv, relative to the clone), TORCH_SPEC, PYTHON,
# TORCHSPLINE_CONSTRAINTS (default constraints.txt; empty: the newest releases pyproject allows).
set -euo pipefail
cd "$(dirname "$0")/.."
VENV="${TORCHSPLINE_VENV:-.venv}"
TORCH_SPEC="${TORCH_SPEC:-torch==2.13.0}"
PYTHON="${PYTHON:-python3}"
CONSTRAINTS="${TORCHSPLINE_CONSTRAINTS-constraints.txt}"

if [ ! -x "$VENV/bin/python" ]; then
    "$PYTHON" -m venv "$VENV"
fi
stamp="$VENV/.torchspline-installed"
# Re-install when the packaging, the pinned versions or the native kernels' sources change.
want="$(cat pyproject.toml setup.py scripts/setup_env.sh ${CONSTRAINTS:+"$CONSTRAINTS"} torchspline/csrc/* | sha256sum | cut -d' ' -f1) $TORCH_SPEC"
if [ "$(cat "$stamp" 2>/dev/null)" != "$want" ]; then
    start=$(date +%s)
    PIP=("$VENV/bin/python" -m pip install --quiet --disable-pip-version-check)
    [ -n "$CONSTRAINTS" ] && PIP+=(--constraint "$CONSTRAINTS")
    "${PIP[@]}" "$TORCH_SPEC"
    # The native kernels (setup.py) compile against the torch just installed, so the package is
    # built without build isolation (an isolated build would download another torch); its build
    # tools come first. ninja lets torch's cpp_extension compile in parallel.
    "${PIP[@]}" "setuptools>=70" wheel ninja
    build=$(date +%s)
    "${PIP[@]}" --no-build-isolation -e ".[test,plot,docs,lint,vision]"
    end=$(date +%s)
    echo "setup_env: set up $VENV in $((end - start)) s (torchspline and its native kernels: $((end - build)) s)" >&2
    "$VENV/bin/python" -c "import torchspline as ts; print('torchspline kernels:', ts.get_kernels())" >&2
    echo "$want" > "$stamp"
fi
