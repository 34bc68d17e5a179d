"""Shared pieces of the train/ command-line scripts: the parser, errors and progress (from
torchspline's own command-line helpers, which the package's demo uses too) and headless plotting."""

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
from torchspline.progress import progress

__all__ = [
    "EXPECTED_ERRORS",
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
]


def pyplot():
    """matplotlib.pyplot on the non-interactive Agg backend (the scripts only write PNG files)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def save_figure(fig, path, dpi: int = 110) -> str:
    """Write a figure and close it (figures are not kept open between plots); returns the path."""
    fig.savefig(path, dpi=dpi)
    pyplot().close(fig)
    return str(path)


def remove_stale(out, names) -> list[str]:
    """Delete the files ``names`` (plain file names, no folders) from the folder ``out`` where they
    exist; returns the paths removed. A job run with --no-plots calls it with the plot files it
    writes otherwise, so that its output folder never mixes a new summary with the plots of an
    earlier run. Only those names are touched, nothing else in ``out``."""
    from pathlib import Path

    out, removed = Path(out), []
    for name in names:
        if Path(name).name != name or name in ("", ".", ".."):
            raise ValueError(f"remove_stale takes plain file names, got {name!r}")
        path = out / name
        if path.is_file() or path.is_symlink():
            path.unlink()
            removed.append(str(path))
    return removed
