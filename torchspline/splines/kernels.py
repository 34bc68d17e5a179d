"""The kernel interface: the per-query work of a spline kind at one order, and its backends.

A spline evaluation has two parts. Per knot, once per call (and reused while the knots are
unchanged): :meth:`SplineKernel.prepare` turns the knot tensors into whatever tables the kernel
wants (for Lie groups the differences d_n = Log(X_{n-1}⁻¹ X_n) and each segment's window). Per
query: :meth:`~SplineKernel.forward` (value and u-derivatives), :meth:`~SplineKernel.backward`
(the analytic vector–Jacobian product w.r.t. the knot tensors and u) and
:meth:`~SplineKernel.jacobians` (the blocks w.r.t. the k active knots). Kernels work in the unit
time u of a segment; the spline applies the chain rule through u = (t − t0)/dt.

The autograd Function (:mod:`._function`) and the spline's ``jacobians`` call only this interface.
Which implementation runs is the process-wide *backend*:

- ``"native"`` (the default where the extension is built): C++ CPU kernels registered as torch
  custom operators (:mod:`._native`); tensors they do not take (other devices, autograd recording
  through the kernel, ``torch.func`` wrappers inside it) go to the torch kernels automatically;
- ``"torch"`` (the default without the extension): eager torch ops, chunked so intermediates stay
  in cache; the reference the other backends are tested against;
- ``"compiled"``: the torch kernels' functions through ``torch.compile`` (tens of seconds of
  compilation per new signature; see :mod:`._compiled`).

The environment variable ``TORCHSPLINE_KERNELS`` sets the backend at import.
"""

from __future__ import annotations

import os
import warnings
from collections.abc import Sequence
from typing import TYPE_CHECKING, Any, Protocol, runtime_checkable

from torch import Tensor

from .._tracing import constant_cache
from . import _native

if TYPE_CHECKING:
    from .kind import SplineKind

BACKENDS = ("native", "torch", "compiled")


def default_backend() -> str:
    """The backend at import without ``TORCHSPLINE_KERNELS``: "native" where built, else "torch"."""
    return "native" if _native.AVAILABLE else "torch"


_active = {"name": default_backend()}


@runtime_checkable
class SplineKernel(Protocol):
    """Per-query evaluation, analytic backward and Jacobian blocks of one kind at one order.

    Shapes: knot tensors as the spline stores them (e.g. (*B, N, 3, 3)); ``start`` (M,) or (*Bt, M)
    long segment indices; ``u`` of the same shape as start, in [0, 1]; outputs in the standard layout
    (value (*B', M, *value_shape), derivatives (*B', M, D)) with *B' the broadcast batch shape.
    """

    order: int

    def prepare(self, knots: Sequence[Tensor]) -> Any:
        """Per-knot tables for the calls below; depends on the knots only (never on the times)."""
        ...

    def forward(self, tables: Any, start: Tensor, u: Tensor, derivatives: int, keep_state: bool) -> tuple[list[Tensor], Any]:
        """[value, d/du, …, d^R/du^R] (R = derivatives) and, if ``keep_state``, what backward needs."""
        ...

    def backward(
        self,
        tables: Any,
        start: Tensor,
        u: Tensor,
        state: Any,
        grads: Sequence[Tensor | None],
        need_u: bool,
        need_knots: Sequence[bool],
    ) -> tuple[list[Tensor | None], Tensor | None]:
        """Cotangents of the knot tensors and of u from cotangents of the u-derivative outputs
        (None for outputs without one); skips what ``need_u`` / ``need_knots`` do not ask for."""
        ...

    def jacobians(self, tables: Any, start: Tensor, u: Tensor, derivatives: int) -> list[Tensor]:
        """Blocks (*B', M, k, D, D) of value (left error), d/du, …, d^R/du^R w.r.t. the left
        perturbations of the k active knots."""
        ...

    def differentiable(self, knots: Sequence[Tensor], start: Tensor, u: Tensor, derivatives: int, method: str) -> list[Tensor]:
        """The u-derivative outputs from plain differentiable torch ops (autograd and forward-mode AD
        record them): ``method="recursive"`` or the classic ``"product"`` rule."""
        ...

    # Optional (the native kernels have them): ``forward_per_second(tables, start, u, derivatives, dt)``
    # and ``backward_per_second(tables, start, u, grads, need_t, need_knots, dt)``, the forward and
    # backward in seconds rather than u, returning None for a call they hand to a torch kernel. The
    # spline calls them through :func:`forward_per_second` / :func:`backward_per_second` below.


def forward_per_second(kernel: SplineKernel, tables: Any, start: Tensor, u: Tensor, derivatives: int, dt: float) -> list[Tensor]:
    """[value, d/dt, …, d^R/dt^R]: the kernel's own per-second forward where it has one (the native
    kernels blend with dt-scaled coefficients), else its u-derivatives divided by dt^r."""
    fast = getattr(kernel, "forward_per_second", None)
    outputs = fast(tables, start, u, derivatives, dt) if fast is not None else None
    if outputs is None:
        raw, _ = kernel.forward(tables, start, u, derivatives, False)
        outputs = [raw[0]] + [x / dt**r for r, x in enumerate(raw[1:], start=1)]
    return outputs


def backward_per_second(
    kernel: SplineKernel,
    tables: Any,
    start: Tensor,
    u: Tensor,
    grads: Sequence[Tensor | None],
    need_t: bool,
    need_knots: Sequence[bool],
    dt: float,
) -> tuple[list[Tensor | None], Tensor | None]:
    """(knot cotangents, ∂L/∂t) from the cotangents of the per-second outputs: the kernel's own
    per-second backward where it has one, else the chain rule through u = (t − t0)/dt around
    :meth:`SplineKernel.backward`."""
    fast = getattr(kernel, "backward_per_second", None)
    result = fast(tables, start, u, grads, need_t, need_knots, dt) if fast is not None else None
    if result is not None:
        return result
    grads = [g if g is None or r == 0 else g / dt**r for r, g in enumerate(grads)]
    knot_grads, grad_u = kernel.backward(tables, start, u, None, grads, need_t, need_knots)
    return knot_grads, (grad_u / dt if need_t and grad_u is not None else None)


def set_kernels(name: str) -> None:
    """Choose the kernel backend for the whole process: ``"native"`` (the default where built),
    ``"torch"`` or ``"compiled"``. Raises RuntimeError for ``"native"`` when the extension is not built."""
    if name not in BACKENDS:
        raise ValueError(f"kernels must be one of {BACKENDS}, got {name!r}")
    if name == "native" and not _native.AVAILABLE:
        raise RuntimeError(f"the native kernels are not available: {_native.UNAVAILABLE_REASON}; {_native.HOW_TO_BUILD}")
    _active["name"] = name


def native_active() -> bool:
    """Whether the native backend is the active one (the per-call native operators — time location,
    knot retraction and checks — follow the kernels' backend, so that "torch" is pure torch)."""
    return _active["name"] == "native"


def native_available() -> bool:
    """Whether the native kernels are built (see :data:`._native.UNAVAILABLE_REASON` otherwise)."""
    return _native.AVAILABLE


def get_kernels() -> str:
    """The active kernel backend's name."""
    return _active["name"]


def kernel_for(kind: SplineKind, order: int) -> SplineKernel:
    """The active backend's kernel for ``kind`` at ``order`` (built once, then cached)."""
    return _cached_kernel(kind, order, _active["name"])


def torch_kernel(kind: SplineKind, order: int) -> SplineKernel:
    """The eager torch kernel (the reference the other backends are tested against)."""
    return _cached_kernel(kind, order, "torch")


@constant_cache
def _cached_kernel(kind: SplineKind, order: int, backend: str) -> SplineKernel:
    return kind.make_kernel(order, backend)


_env = os.environ.get("TORCHSPLINE_KERNELS")
if _env:
    set_kernels(_env)
elif not _native.AVAILABLE and not os.environ.get("TORCHSPLINE_NO_NATIVE"):
    warnings.warn(
        f"torchspline runs on its pure-torch kernels: {_native.UNAVAILABLE_REASON}. The native CPU kernels are several "
        f"times faster; {_native.HOW_TO_BUILD}. Set TORCHSPLINE_KERNELS=torch to silence this.",
        RuntimeWarning,
        stacklevel=2,
    )
