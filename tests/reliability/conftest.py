"""Every reliability test runs torch on one intra-op thread (a loaded 2-core machine; see
``tests.conftest.single_threaded``). The determinism tests switch to 2 threads deliberately and
locally; the fixture restores the setting afterwards either way."""

from __future__ import annotations

import pytest

from ..conftest import single_threaded


@pytest.fixture(autouse=True)
def _one_thread():
    with single_threaded():
        yield


def pytest_terminal_summary(terminalreporter):
    """How many fuzz cases ran (part 3 of the Reliability issue asks for the count)."""
    from . import fuzz

    if fuzz.TOTALS:
        cases = sum(c for c, _, _ in fuzz.TOTALS.values())
        failures = sum(f for _, f, _ in fuzz.TOTALS.values())
        notes = sum(n for _, _, n in fuzz.TOTALS.values())
        terminalreporter.write_sep(
            "-", f"malformed-input fuzzing: {cases} cases in {len(fuzz.TOTALS)} groups, {failures} failing cases, {notes} notes"
        )
