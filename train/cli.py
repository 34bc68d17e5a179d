"""Shared pieces of the train/ command-line scripts: the help formatter and headless plotting."""

from __future__ import annotations

import argparse


class DefaultsHelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """Shows defaults, except None (resolved per --quick, as the help text says) and flags."""

    def _get_help_string(self, action):
        if action.default is None or action.default is False:
            return action.help
        return super()._get_help_string(action)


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
