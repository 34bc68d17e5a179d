"""The estimation tests run single-threaded (see tests.conftest.single_threaded)."""

import pytest

from tests.conftest import single_threaded


@pytest.fixture(scope="package", autouse=True)
def _single_thread():
    with single_threaded():
        yield
