#!/usr/bin/env bash
# The suite against the newest releases that pyproject.toml's ranges admit, in a fresh venv of its
# own (.venv-latest; the project's .venv is not touched): what a user installing today gets. A
# scheduled job would run this; here it is `bash run.sh test-latest [pytest args]`.
#
# With --lock (`bash run.sh lock`) a passing run writes those versions to constraints.txt, the file
# the set-up installs from; review the diff and commit it. torch stays at TORCH_SPEC in both.
#
# The editable install builds the native kernels inside the clone (torchspline/_native_ops*.so),
# against the same pinned torch, so the project's .venv keeps working; do not run this while the
# project's own suite runs.
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
lock=0
if [ "${1:-}" = "--lock" ]; then
    lock=1
    shift
fi
VENV="$ROOT/.venv-latest"
rm -rf "$VENV"
TORCHSPLINE_VENV="$VENV" TORCHSPLINE_CONSTRAINTS="" bash "$ROOT/scripts/setup_env.sh"
"$VENV/bin/python" -m pip freeze --all --exclude-editable --disable-pip-version-check |
    grep -viE '^(pip|torch)==' | LC_ALL=C sort -f > "$VENV/freeze.txt"
echo "test-latest: versions that differ from constraints.txt (< locked, > newest):" >&2
diff <(grep -v '^#' "$ROOT/constraints.txt" | LC_ALL=C sort -f) "$VENV/freeze.txt" | grep '^[<>]' >&2 || echo "  none" >&2

status=0
# The suite as `bash run.sh test` runs it, in this venv as it is.
TORCHSPLINE_VENV="$VENV" TORCHSPLINE_NO_SETUP=1 bash "$ROOT/run.sh" test "$@" || status=$?
if [ "$lock" = 1 ]; then
    if [ "$status" != 0 ]; then
        echo "lock: the suite failed on the newest releases (exit $status); constraints.txt is unchanged" >&2
        exit "$status"
    fi
    {
        echo "# The exact versions the test suite last passed with (torch is pinned by TORCH_SPEC in"
        echo "# scripts/setup_env.sh). Regenerate with: bash run.sh lock"
        cat "$VENV/freeze.txt"
    } > "$ROOT/constraints.txt"
    echo "lock: wrote $ROOT/constraints.txt ($(wc -l < "$VENV/freeze.txt") packages)" >&2
fi
exit "$status"
