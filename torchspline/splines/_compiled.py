"""The ``"compiled"`` kernel backend: the eager chunk functions through ``torch.compile``.

The eager component-major kernels are the default and the reference; the compiled backend
(``ts.set_kernels("compiled")``, or the older switch :func:`compile_kernels`) routes the same
functions through ``torch.compile`` (inductor), which fuses each chunk's few hundred elementwise ops
into a handful of loops without temporaries. It is opt-in because the first call for each new kernel
signature (group, order, derivative count, which cotangents, chunk shape) compiles first — tens of
seconds on 2 cores (benchmarks/speed.py measures it); inductor caches the generated code on disk, so
later processes start faster. On CPU it needs a C++ compiler; if compilation fails the eager kernels
are used from then on (with a warning), which compute the same values.

It applies to evaluations that autograd does not record: ``evaluate`` under ``torch.no_grad``, and
the forward and analytic backward of the default ``backward="analytic"`` path (so training loops
benefit too). ``backward="autograd"``, ``create_graph=True`` and ``method="product"`` always run
eagerly.
"""

from __future__ import annotations

import functools
import warnings

import torch

from . import kernels

_failed = {"value": False}


def compile_kernels(enabled: bool = True) -> None:
    """Switch to the ``"compiled"`` kernel backend, or back to the default one (process-wide).

    The same as ``ts.set_kernels("compiled")``, or ``ts.set_kernels(kernels.default_backend())``
    ("native" where built, else "torch") for ``enabled=False``. Raises the dynamo recompile limit to
    64, since each (group, order, derivative count) is its own graph.
    """
    kernels.set_kernels("compiled" if enabled else kernels.default_backend())
    if enabled:
        _failed["value"] = False
        torch._dynamo.config.cache_size_limit = max(torch._dynamo.config.cache_size_limit, 64)


def kernels_compiled() -> bool:
    """Whether the ``"compiled"`` backend is active."""
    return kernels.get_kernels() == "compiled"


def active(compiled: bool) -> bool:
    """Whether a kernel of the compiled backend compiles its next call (not under autograd recording)."""
    return compiled and not _failed["value"] and not torch.is_grad_enabled()


@functools.cache
def _compiled(fn):
    return torch.compile(fn)


def run(fn, compiled: bool, *args):
    """fn(*args), through torch.compile when :func:`active`, else eagerly."""
    if not active(compiled):
        return fn(*args)
    try:
        return _compiled(fn)(*args)
    except Exception as error:  # e.g. no C++ compiler; the eager kernel computes the same values
        warnings.warn(
            f"torch.compile of the spline kernel {fn.__name__} failed ({type(error).__name__}: {error}); "
            f"finishing this call on the eager torch kernels and using the {kernels.default_backend()!r} kernels from now on",
            RuntimeWarning,
            stacklevel=2,
        )
        _failed["value"] = True
        kernels.set_kernels(kernels.default_backend())
        return fn(*args)
