"""Shared pieces of the train/ command-line scripts: the parser, errors and progress (from
torchspline's own command-line helpers, which the package's demo uses too), headless plotting
(from torchspline._plotting, which the calibration reports use too) and the knot-spacing option."""

from __future__ import annotations

from torchspline._cli import (
    EXPECTED_ERRORS,
    HelpFormatter,
    JobError,
    add_debug,
    auto_or_positive_float,
    existing_path,
    nonnegative_float,
    nonnegative_int,
    parser,
    positive_float,
    positive_int,
    run_job,
)
from torchspline._plotting import PLOT_POINTS, envelope, pyplot, remove_stale, save_figure, thin
from torchspline.progress import progress

__all__ = [
    "EXPECTED_ERRORS",
    "PLOT_POINTS",
    "HelpFormatter",
    "JobError",
    "add_debug",
    "auto_or_positive_float",
    "existing_path",
    "nonnegative_float",
    "nonnegative_int",
    "parser",
    "positive_float",
    "positive_int",
    "progress",
    "pyplot",
    "remove_stale",
    "run_job",
    "save_figure",
    "thin",
    "envelope",
    "knot_spacing_option",
]


def knot_spacing_option(dt, times, gyro, accel, order: int) -> tuple[float, str]:
    """A job's ``--dt`` as (spacing [s], why): a number as given, ``"auto"`` from the bandwidth of
    the IMU samples the job passes (:func:`torchspline.fitting.suggest_imu_dt`; accel may be None),
    with an error that says how to fix the spacing by hand when the samples do not allow a choice."""
    if dt != "auto":
        return float(dt), f"--dt {dt:g}"
    import torchspline as ts

    try:
        s = ts.fitting.suggest_imu_dt(times, gyro, accel, order=order)
    except ValueError as error:
        raise ValueError(f"--dt auto: {error}; give the knot spacing with --dt S") from None
    return s.dt, s.reason
