"""What every command line of the project shares: its program name, ``--debug``, and one message
with exit code 2 for the errors a user can fix (a missing or broken file, a bad value).

Those errors are :data:`EXPECTED_ERRORS`: a file that is missing, unreadable or malformed
(``OSError``, :class:`~torchspline.io.FormatError`) and values the library or the job refuses
(``ValueError``, :class:`JobError`), and a missing optional package that the message names
(:class:`~torchspline.detection.DetectorUnavailable`: OpenCV for images). Anything else is a bug and keeps its traceback. ``--debug``
shows the traceback of an expected error too.
"""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Callable, Sequence
from pathlib import Path

from .detection import DetectorUnavailable
from .io.recording import FormatError


class JobError(Exception):
    """A job cannot go on with what it was given (e.g. two clocks that do not overlap); the
    message says what to change."""


EXPECTED_ERRORS: tuple[type[BaseException], ...] = (FormatError, OSError, ValueError, JobError, DetectorUnavailable)
# Set by run_job from the TORCHSPLINE_PROG variable (run.sh names its own entry there) and read by
# program_name; popped, so that processes the job starts do not inherit it.
_program_override: str | None = None


class HelpFormatter(argparse.ArgumentDefaultsHelpFormatter, argparse.RawDescriptionHelpFormatter):
    """argparse's "(default: X)" after each help text, except where there is nothing to say: a
    default of None or False (the help text says what happens), or a help text that already names
    its default. The description and epilog keep their line breaks (they are docstring text)."""

    def _get_help_string(self, action):
        text = action.help or ""
        if action.default is None or action.default is False or action.default == [] or "default" in text:
            return text
        return super()._get_help_string(action)


def program_name(module: str) -> str:
    """The name usage lines show: ``python -m MODULE``, or the run.sh entry that started the job."""
    return _program_override or f"python -m {module}"


def parser(module: str, description: str | None, **options) -> argparse.ArgumentParser:
    """An ArgumentParser for the job ``module`` (its program name, the shared help formatter;
    ``options`` such as ``epilog`` go to argparse); call :func:`add_debug` after the job's own options."""
    return argparse.ArgumentParser(prog=program_name(module), description=description, formatter_class=HelpFormatter, **options)


def add_debug(p: argparse.ArgumentParser) -> argparse.ArgumentParser:
    p.add_argument("--debug", action="store_true", help="show the Python traceback of an error instead of a one-line message")
    return p


def existing_path(value: str) -> Path:
    """argparse ``type=`` for an input file or folder: it must exist (relative to the current directory)."""
    path = Path(value)
    if not path.exists():
        where = "" if path.is_absolute() else f" (looked in {Path.cwd()})"
        raise argparse.ArgumentTypeError(f"no such file or folder: {value}{where}")
    return path


def _number(kind: type, test, wanted: str):
    def parse(value: str):
        try:
            number = kind(value)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{value!r} is not {'an integer' if kind is int else 'a number'}") from None
        if not test(number):
            raise argparse.ArgumentTypeError(f"must be {wanted}, got {value}")
        return number

    parse.__name__ = f"{wanted} {kind.__name__}"
    return parse


#: argparse ``type=`` for values that must be > 0 (a spacing, a rate, a duration, a σ) or ≥ 0 / ≥ 1 counts:
#: a bad value is refused with the usage line before any work starts.
positive_float = _number(float, lambda x: x > 0 and x < float("inf"), "positive")
nonnegative_float = _number(float, lambda x: x >= 0 and x < float("inf"), "zero or more")
positive_int = _number(int, lambda x: x > 0, "positive")
nonnegative_int = _number(int, lambda x: x >= 0, "zero or more")


def auto_or_positive_float(value: str) -> str | float:
    """argparse ``type=`` for a value the job can choose itself: ``"auto"``, or a number > 0 (a knot
    spacing given explicitly)."""
    if value.strip().lower() == "auto":
        return "auto"
    try:
        return positive_float(value)
    except argparse.ArgumentTypeError:
        raise argparse.ArgumentTypeError(f"must be 'auto' or a positive number, got {value!r}") from None


auto_or_positive_float.__name__ = "'auto' or positive float"


def error_message(error: BaseException) -> str:
    """One line for an expected error: its message (an OSError's file name included)."""
    if isinstance(error, OSError) and error.filename is not None and str(error.filename) not in str(error):
        return f"{error.strerror or error}: {error.filename}"
    text = str(error).strip() or type(error).__name__
    if isinstance(error, FileNotFoundError) and "looked in" not in text and not os.path.isabs(text.rsplit(": ", 1)[-1]):
        text += f" (relative to {Path.cwd()})"
    return text


def run_job(main: Callable[[list[str]], object], module: str, argv: Sequence[str] | None = None) -> int:
    """Run a job's ``main(argv)`` as a command: an expected error becomes ``PROG: error: message``
    on stderr and exit code 2 (the code argparse uses for bad options); with ``--debug`` it is
    raised with its traceback. Returns the exit code (0) for ``sys.exit``."""
    global _program_override
    _program_override = os.environ.pop("TORCHSPLINE_PROG", None) or _program_override
    argv = list(sys.argv[1:] if argv is None else argv)
    try:
        main(argv)
    except EXPECTED_ERRORS as error:
        if "--debug" in argv:
            raise
        print(f"{program_name(module)}: error: {error_message(error)}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"{program_name(module)}: interrupted", file=sys.stderr)
        return 130
    return 0
