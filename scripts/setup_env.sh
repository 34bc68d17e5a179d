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
# Re-install when the packaging or the native kernels' sources change.
want="$(cat pyproject.toml setup.py scripts/setup_env.sh torchspline/csrc/* | sha256sum | cut -d' ' -f1) $TORCH_SPEC"
if [ "$(cat "$stamp" 2>/dev/null)" != "$want" ]; then
    PIP=("$VENV/bin/python" -m pip install --quiet --disable-pip-version-check)
    "${PIP[@]}" "$TORCH_SPEC"
    # The native kernels (setup.py) compile against the torch just installed, so the package is
    # built without build isolation (an isolated build would download another torch); its build
    # tools come first. ninja lets torch's cpp_extension compile in parallel.
    "${PIP[@]}" "setuptools>=70" wheel ninja
    start=$(date +%s)
    "${PIP[@]}" --no-build-isolation -e ".[test,plot,docs,lint]"
    echo "setup_env: installed torchspline in $(( $(date +%s) - start )) s" >&2
    "$VENV/bin/python" -c "import torchspline as ts; print('torchspline kernels:', ts.get_kernels())" >&2
    echo "$want" > "$stamp"
fi
