"""Hypothesis profiles for the property suite, and single-threaded torch for the whole package.

Profiles (pick with ``TORCHSPLINE_HYPOTHESIS_PROFILE=<name>``; default ``ci``):

- ``ci``: deterministic (``derandomize=True``, no example database), no deadline, no shrinking,
  the per-test-item example counts given in the test modules (~3400 examples in all). The spline
  tests draw 2 examples per item of the full grid (216 items: 6 kinds × 6 orders × 3 batches × 2
  dtypes) and 1 per (kind, batch, dtype) item: 2304 spline cases, as many as 3 and 2 per item gave
  over the 4 kinds before SE2 and SO2 were added. The whole
  directory runs in ~60 s on one thread of a loaded 2-core machine (budget: 90 s).
- ``thorough``: 10x the examples, random seeds (``--hypothesis-seed=N`` reproduces a run),
  shrinking, for hunting bugs by hand.

The profile is applied per test through :func:`property_settings` rather than with
``settings.load_profile``, so collecting this package changes nothing for other tests.
"""

from __future__ import annotations

import os

import pytest
from hypothesis import HealthCheck, Phase, settings

from ..conftest import single_threaded

_COMMON = dict(
    deadline=None,  # shared, noisy machine: timing says nothing about correctness here
    print_blob=True,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
)
# ci skips the shrink phase: a failing example is already small and fully printed (every case is
# rebuilt from its printed fields), and shrinking each of dozens of parametrized items would take
# minutes. thorough shrinks.
settings.register_profile(
    "ci",
    derandomize=True,
    database=None,
    phases=[Phase.explicit, Phase.reuse, Phase.generate, Phase.target],
    **_COMMON,
)
settings.register_profile("thorough", derandomize=False, database=None, **_COMMON)
_SCALE = {"ci": 1, "thorough": 10}

PROFILE = os.environ.get("TORCHSPLINE_HYPOTHESIS_PROFILE", "ci")
if PROFILE not in _SCALE:
    raise ValueError(f"TORCHSPLINE_HYPOTHESIS_PROFILE must be one of {sorted(_SCALE)}, got {PROFILE!r}")


def property_settings(max_examples: int) -> settings:
    """The active profile with ``max_examples`` examples per test item (scaled by the profile)."""
    return settings(settings.get_profile(PROFILE), max_examples=max_examples * _SCALE[PROFILE])


@pytest.fixture(scope="package", autouse=True)
def _single_thread():
    with single_threaded():
        yield
