"""Progress reporting that suits where the output goes: a tqdm bar on a terminal, plain lines in a log.

A bar redrawn with carriage returns is unreadable once stderr is redirected to a file (and it
interleaves with the table a job prints at the end), so when stderr is not a terminal — or tqdm,
from the ``plot`` extra, is not installed — :func:`progress` returns a :class:`PlainProgress` that
writes one complete line per reported step instead::

    bar = progress(30, "Levenberg–Marquardt", unit="it", every=1)
    for ...:
        bar.update(1)
        bar.set_postfix(cost=f"{cost:.6g}")
    bar.close()
"""

from __future__ import annotations

import sys
import time
from typing import Any, TextIO


def is_terminal(stream: TextIO | None = None) -> bool:
    """Whether ``stream`` (default: stderr) is an interactive terminal."""
    stream = sys.stderr if stream is None else stream
    try:
        return bool(stream.isatty())
    except (AttributeError, ValueError):  # a replaced or closed stream
        return False


class PlainProgress:
    """The tqdm calls the jobs use (update, set_postfix, set_description, write, close), written
    as plain lines ``desc: n/total unit, seconds, key=value, …``: one every ``every`` steps (default
    about a tenth of ``total``) and one when closed, if a step was taken since the last line.

    A step's line waits for the postfix that follows its ``update`` (the jobs call ``update`` then
    ``set_postfix``), so that each line carries the values of its own step."""

    def __init__(
        self,
        total: int | None,
        desc: str = "",
        unit: str = "it",
        every: int | None = None,
        initial: int = 0,
        file: TextIO | None = None,
    ):
        self.total, self.desc, self.unit = total, desc, unit
        self.every = max(1, every if every is not None else (total or 10) // 10)
        self.file = file
        self.n = self._printed = initial
        self._due, self._postfix = False, ""
        self._start = time.perf_counter()

    def update(self, n: int = 1) -> None:
        self._flush()
        before = self.n
        self.n += n
        self._due = self.n // self.every > before // self.every

    def set_postfix(self, **values: Any) -> None:
        self._postfix = ", ".join(f"{key}={value}" for key, value in values.items())
        self._flush()

    def set_description(self, desc: str) -> None:
        self._flush()  # the finished step's line keeps its own description
        self.desc = desc

    def write(self, text: str) -> None:
        self._flush()
        self._emit(text)

    def _emit(self, text: str) -> None:
        print(text, file=self.file or sys.stderr, flush=True)

    def _flush(self) -> None:
        if self._due:
            count = f"{self.n}/{self.total}" if self.total else str(self.n)
            text = f"{self.desc}: {count} {self.unit}, {time.perf_counter() - self._start:.1f} s"
            self._emit(text + (f", {self._postfix}" if self._postfix else ""))
            self._due, self._printed = False, self.n

    def close(self) -> None:
        self._due = self._due or self.n != self._printed
        self._flush()

    def __enter__(self) -> PlainProgress:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class NoProgress(PlainProgress):
    """The same calls, printing nothing (progress turned off); ``write`` still prints."""

    def _flush(self) -> None:
        self._due = False


def progress(
    total: int | None,
    desc: str = "",
    unit: str = "it",
    enabled: bool = True,
    every: int | None = None,
    initial: int = 0,
    **tqdm_options,
):
    """A progress reporter on stderr: tqdm on a terminal, :class:`PlainProgress` otherwise, and
    :class:`NoProgress` when not ``enabled``. ``every``: the steps per plain line (tqdm ignores
    it); ``initial``: steps already done (a resumed run); ``tqdm_options`` go to tqdm only
    (``leave``, ``unit_scale``, …)."""
    if not enabled:
        return NoProgress(total, desc, unit, initial=initial)
    if is_terminal():
        try:
            from tqdm import tqdm
        except ImportError:  # the bar is optional; lines still report progress
            pass
        else:
            return tqdm(total=total, desc=desc, unit=unit, initial=initial, file=sys.stderr, dynamic_ncols=True, **tqdm_options)
    return PlainProgress(total, desc, unit, every, initial)
