#!/usr/bin/env bash
# The project's entry points; each sets up .venv on first use (scripts/setup_env.sh).
#   bash run.sh fit [args]    — the main job: the real-data IMU + motion-capture fit (train.fit_imu)
#   bash run.sh test [args]   — the test suite (pytest)
#   bash run.sh demo [args]   — a random SO(3)×R³ trajectory, evaluated and plotted
#   bash run.sh simulated [args] — the paper's simulated experiment (train.fit_simulated)
#   bash run.sh bench [args]  — the speed benchmark (benchmarks/speed.py; --quick for < 1 min)
#   bash run.sh learn [args]  — a network predicting spline knots from IMU windows (train.learn_layer)
#   bash run.sh learn-ddp [args] — the same under torchrun, 2 processes, DDP on gloo
#   bash run.sh robot [args]  — joint-space trajectory optimization through end-effector targets (train.robot_reach)
#   bash run.sh sliding [args] — sliding-window estimation with extend_to / pop_front (train.sliding_window)
#   bash run.sh camera [args] — camera–IMU calibration on a simulated rolling-shutter recording (train.fit_camera_imu; --quick)
#   bash run.sh convert [args] — write a recording (default: the BROAD excerpt) as EuRoC, TUM or a ROS bag (train.convert)
#   bash run.sh docs [args]   — the documentation site: mkdocs build --strict into out/docs/site (mkdocs.yml, docs/)
#   bash run.sh lint          — ruff (lint + format check), mypy, and the import-cycle check (scripts/check_imports.py)
set -euo pipefail
cd "$(dirname "$0")"
bash scripts/setup_env.sh
PY="${TORCHSPLINE_VENV:-.venv}/bin/python"
cmd="${1:-}"
shift || true
case "$cmd" in
    fit) exec "$PY" -m train.fit_imu "$@" ;;
    demo) exec "$PY" -m torchspline.demo "$@" ;;
    simulated) exec "$PY" -m train.fit_simulated "$@" ;;
    test) exec "$PY" -m pytest "$@" ;;
    bench) exec "$PY" -m benchmarks.speed "$@" ;;
    learn) exec "$PY" -m train.learn_layer "$@" ;;
    learn-ddp) exec "$(dirname "$PY")/torchrun" --nproc_per_node=2 -m train.learn_layer "$@" ;;
    robot) exec "$PY" -m train.robot_reach "$@" ;;
    sliding) exec "$PY" -m train.sliding_window "$@" ;;
    camera) exec "$PY" -m train.fit_camera_imu "$@" ;;
    convert) exec "$PY" -m train.convert "$@" ;;
    docs) exec "$PY" -m mkdocs build --strict "$@" ;;
    lint)
        BIN="$(dirname "$PY")"
        "$BIN/ruff" check . && "$BIN/ruff" format --check . && "$BIN/mypy" && "$PY" scripts/check_imports.py ;;
    *) echo "usage: bash run.sh {fit|test|demo|simulated|bench|learn|learn-ddp|robot|sliding|camera|convert|docs|lint} [args...]" >&2; exit 2 ;;
esac
