"""Small helpers for code that torch.compile (dynamo) and torch.func transforms trace.

- :func:`functorch_wrapped` asks whether tensors are torch.func wrappers without calling the
  pybind builtin under dynamo, which cannot trace it (and warns about it): there the answer is no.
- :func:`apply_function` is ``Function.apply`` without its per-call signature binding, outside
  torch.func transforms and torch.compile.
- :func:`constant_cache` is ``functools.cache`` for pure functions of hashable constants (an
  order, a dtype, a kernel name). Dynamo ignores an lru_cache wrapper and traces the wrapped
  function anyway, warning that this may be silently wrong; under dynamo this calls the plain
  function directly, which is what dynamo would do, without the warning — and right, since the
  result depends only on the constant arguments.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import TypeVar

import torch
from torch import Tensor

F = TypeVar("F", bound=Callable)


def functorch_wrapped(*tensors: Tensor | None) -> bool:
    """Whether any of ``tensors`` is wrapped by a torch.func transform (vmap, grad, jvp, …).

    Outside every transform no live tensor is (``Function.apply`` unwraps wrappers that outlived
    their transform), which one cheap global test answers before any per-tensor check."""
    if torch.compiler.is_compiling() or not torch._C._are_functorch_transforms_active():
        return False
    return any(t is not None and torch._C._functorch.is_functorch_wrapped_tensor(t) for t in tensors)


def apply_function(function: type[torch.autograd.Function], *args):
    """``function.apply(*args)`` for positional arguments only.

    ``Function.apply`` binds the arguments to ``forward``'s signature with ``inspect.signature`` on
    every call of a Function with ``setup_context`` (the form torch.func needs), which costs more
    than a small spline evaluation itself; without a torch.func transform active that binding does
    nothing for positional arguments, so this calls the C++ apply directly. Under a transform or
    while torch.compile traces, it is the full ``function.apply``.
    """
    if torch.compiler.is_compiling() or torch._C._are_functorch_transforms_active():
        return function.apply(*args)
    return super(torch.autograd.Function, function).apply(*args)  # type: ignore[misc]


def constant_cache(fn: F) -> F:
    """``functools.cache(fn)``, bypassed while torch.compile traces (see the module docstring)."""
    cached = functools.cache(fn)

    @functools.wraps(fn)
    def lookup(*args, **kwargs):
        if torch.compiler.is_compiling():
            return fn(*args, **kwargs)
        return cached(*args, **kwargs)

    lookup.cache_clear = cached.cache_clear  # type: ignore[attr-defined]
    lookup.cache_info = cached.cache_info  # type: ignore[attr-defined]
    return lookup  # type: ignore[return-value]
