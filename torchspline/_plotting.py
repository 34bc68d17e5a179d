"""Headless figures for the reports of jobs and calibration sessions: matplotlib on the Agg
backend (imported on first use: matplotlib is an optional extra), curves thinned for drawing, PNG
files written fast, and the removal of an earlier run's plots."""

from __future__ import annotations

# Samples drawn per curve: a line across a 14-inch figure at 110 dpi covers ~1500 pixel columns, so
# 4000 points (the minimum and maximum of each of 2000 buckets) draw the same picture as 50,000
# samples — in a fraction of the time (rendering, layout and PNG encoding grow with the samples).
PLOT_POINTS = 4000


def pyplot():
    """matplotlib.pyplot on the non-interactive Agg backend (the reports only write PNG files)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def envelope(t, y, points: int = PLOT_POINTS):
    """(t, y) of a curve thinned for drawing as a line: with more than ``points`` samples, each of
    points/2 buckets of consecutive samples is replaced by its minimum and maximum (in time order),
    so the drawn line covers the same vertical range in every pixel column and spikes stay visible.
    t, y: (n,) arrays or tensors; returns numpy arrays."""
    import numpy as np

    t, y = np.asarray(t), np.asarray(y)
    n, buckets = len(t), max(points // 2, 1)
    if n <= points:
        return t, y
    size = -(-n // buckets)  # ceil
    padded = np.concatenate((y, np.full(buckets * size - n, y[-1])))  # the last value repeated: no new extremes
    Y = padded.reshape(buckets, size)
    base = np.arange(buckets) * size
    lo, hi = base + Y.argmin(1), base + Y.argmax(1)
    index = np.minimum(np.stack((np.minimum(lo, hi), np.maximum(lo, hi)), 1).reshape(-1), n - 1)
    return t[index], y[index]


def thin(*arrays, points: int = PLOT_POINTS):
    """Every k-th sample of equally long arrays (numpy), at most ``points`` of them: for markers
    drawn as a reference under a curve, where 50,000 overlapping dots look like 4,000."""
    import numpy as np

    step = max(1, -(-len(arrays[0]) // points))
    return tuple(np.asarray(a)[::step] for a in arrays)


def save_figure(fig, path, dpi: int = 110) -> str:
    """Write a figure and close it (figures are not kept open between plots); returns the path.
    PNG at zlib level 1: a third of the default's encoding time, files ~1.5× larger."""
    fig.savefig(path, dpi=dpi, pil_kwargs={"compress_level": 1})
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
