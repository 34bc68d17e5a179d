"""Opt-in torch.compile of the per-query kernels.

The eager component-major kernels are the default and the reference; :func:`compile_kernels`
routes the same functions through ``torch.compile`` (inductor), which fuses each chunk's few
hundred elementwise ops into a handful of loops without temporaries. It is opt-in because the
first call for each new kernel signature (group, order, derivative count, which cotangents, chunk
shape) compiles first — measured in benchmarks/RESULTS.md, tens of seconds on 2 cores; inductor
caches the generated code on disk, so later processes start faster. On CPU it needs a C++
compiler; if compilation fails the eager kernels are used (with a warning), which compute the
same values.
"""

from __future__ import annotations

import functools
import warnings

import torch

_settings = {"enabled": False}


def compile_kernels(enabled: bool = True) -> None:
    """Run the per-query SO(3)/SE(3) spline kernels through ``torch.compile`` (process-wide).

    Applies to evaluations that autograd does not record: ``evaluate`` under ``torch.no_grad``,
    and the forward and analytic backward of the default ``backward="analytic"`` path (so
    training loops benefit too). ``backward="autograd"``, ``create_graph=True`` and
    ``method="product"`` always run eagerly. Raises the dynamo recompile limit to 64, since each
    (group, order, derivative count) is its own graph.
    """
    _settings["enabled"] = bool(enabled)
    if enabled:
        torch._dynamo.config.cache_size_limit = max(torch._dynamo.config.cache_size_limit, 64)


def kernels_compiled() -> bool:
    """Whether :func:`compile_kernels` is on."""
    return _settings["enabled"]


def active() -> bool:
    """Whether the next kernel call goes through torch.compile."""
    return _settings["enabled"] and not torch.is_grad_enabled()


@functools.lru_cache(maxsize=None)
def _compiled(fn):
    return torch.compile(fn)


def run(fn, *args):
    """fn(*args), through torch.compile when :func:`active`, else eagerly."""
    if not active():
        return fn(*args)
    try:
        return _compiled(fn)(*args)
    except Exception as error:  # e.g. no C++ compiler; the eager kernel computes the same values
        warnings.warn(
            f"torch.compile of the spline kernel {fn.__name__} failed ({type(error).__name__}: {error}); "
            "using the eager kernels from now on",
            RuntimeWarning,
            stacklevel=2,
        )
        _settings["enabled"] = False
        return fn(*args)
