#!/usr/bin/env bash
# The project's entry points; each sets up .venv on first use (scripts/setup_env.sh).
#   bash run.sh fit [args]    — the main job: the real-data IMU + motion-capture fit (train.fit_imu)
#   bash run.sh test [args]   — the test suite (pytest)
#   bash run.sh test-latest [args] — the suite against the newest releases, in a separate .venv-latest
#   bash run.sh lock          — test-latest, then (if it passes) write its versions to constraints.txt
#   bash run.sh demo [args]   — a random SO(3)×R³ trajectory, evaluated and plotted
#   bash run.sh simulated [args] — the paper's simulated experiment (train.fit_simulated)
#   bash run.sh bench [args]  — the speed benchmark (benchmarks/speed.py; --quick for < 1 min)
#   bash run.sh bench-learning [args] — a training step through SplineLayer, and its PyPose counterpart (benchmarks/learning_step.py; --quick)
#   bash run.sh learn [args]  — a network predicting spline knots from IMU windows (train.learn_layer)
#   bash run.sh learn-ddp [args] — the same under torchrun, 2 processes, DDP on gloo
#   bash run.sh robot [args]  — joint-space trajectory optimization through end-effector targets (train.robot_reach)
#   bash run.sh sliding [args] — sliding-window estimation with extend_to / pop_front (train.sliding_window)
#   bash run.sh camera [args] — camera–IMU calibration (train.fit_camera_imu): Kalibr's files (--corners, --imu,
#                               --target, --camchain, --imu-yaml), or a simulated rolling-shutter rig (no inputs; --quick)
#   bash run.sh calibrate-camera [args] — camera intrinsics from target corners (train.calibrate_camera)
#   bash run.sh detect [args] — target corners detected in images, a EuRoC camera folder or a bag (train.detect_corners)
#   bash run.sh convert [args] — write a recording (default: the BROAD excerpt) as EuRoC, TUM or a ROS bag (train.convert)
#   bash run.sh docs [args]   — the documentation site: mkdocs build --strict into out/docs/site (mkdocs.yml, docs/)
#   bash run.sh lint          — ruff (lint + format check), mypy, and the import-cycle check (scripts/check_imports.py)
#
# run.sh does not change directory: a relative path given to any entry (--data, --out, a test file)
# means the same as it would to any other command run from where you are. Outputs default to
# out/<job>/ under the current directory; the bundled data is found inside the clone. A job's
# expected errors (a missing or broken file, a bad value) are one message and exit code 2; its
# --debug option shows the traceback instead.
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
cmd="${1:-}"
shift || true
case "$cmd" in
    test-latest) exec bash "$ROOT/scripts/test_latest.sh" "$@" ;;
    lock) exec bash "$ROOT/scripts/test_latest.sh" --lock "$@" ;;
esac
# TORCHSPLINE_NO_SETUP=1 uses the venv as it is (one you manage yourself: TORCHSPLINE_VENV=/path).
[ -n "${TORCHSPLINE_NO_SETUP:-}" ] || bash "$ROOT/scripts/setup_env.sh"
VENV="${TORCHSPLINE_VENV:-.venv}"
[[ "$VENV" = /* ]] || VENV="$ROOT/$VENV"  # setup_env.sh reads a relative TORCHSPLINE_VENV inside the clone
PY="$VENV/bin/python"
# train/ and benchmarks/ are modules of the clone, not of the installed package.
export PYTHONPATH="$ROOT${PYTHONPATH:+:$PYTHONPATH}"

# pytest collects its configured testpaths only when started in the clone; from anywhere else, and
# whenever no argument names a test file or folder, the clone's tests/ is given explicitly.
names_a_path() {
    local arg
    for arg in "$@"; do
        [[ "$arg" != -* && -e "${arg%%::*}" ]] && return 0
    done
    return 1
}

# A job's usage line and error messages name the entry it was started by (TORCHSPLINE_PROG).
job() {
    local module="$1"
    shift
    TORCHSPLINE_PROG="run.sh $cmd" exec "$PY" -m "$module" "$@"
}

case "$cmd" in
    fit) job train.fit_imu "$@" ;;
    demo) job torchspline.demo "$@" ;;
    simulated) job train.fit_simulated "$@" ;;
    test)
        names_a_path "$@" || set -- "$@" "$ROOT/tests"
        exec "$PY" -m pytest --rootdir "$ROOT" -c "$ROOT/pyproject.toml" "$@" ;;
    bench) job benchmarks.speed "$@" ;;
    bench-learning) job benchmarks.learning_step "$@" ;;
    learn) job train.learn_layer "$@" ;;
    learn-ddp) TORCHSPLINE_PROG="run.sh learn-ddp" exec "$VENV/bin/torchrun" --nproc_per_node=2 -m train.learn_layer "$@" ;;
    robot) job train.robot_reach "$@" ;;
    sliding) job train.sliding_window "$@" ;;
    camera) job train.fit_camera_imu "$@" ;;
    calibrate-camera) job train.calibrate_camera "$@" ;;
    detect) job train.detect_corners "$@" ;;
    convert) job train.convert "$@" ;;
    docs) exec "$PY" -m mkdocs build --strict -f "$ROOT/mkdocs.yml" "$@" ;;
    lint)
        # The checks are of the clone itself, so they run there.
        cd "$ROOT"
        "$VENV/bin/ruff" check . && "$VENV/bin/ruff" format --check . && "$VENV/bin/mypy" && "$PY" scripts/check_imports.py ;;
    *)
        echo "usage: bash run.sh {fit|test|test-latest|lock|demo|simulated|bench|bench-learning|learn|learn-ddp|robot|sliding|camera|calibrate-camera|detect|convert|docs|lint} [args...]" >&2
        exit 2 ;;
esac
