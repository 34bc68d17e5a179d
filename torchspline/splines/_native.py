"""The ``"native"`` kernel backend: C++ CPU kernels (``torchspline/csrc``) as torch custom operators.

The extension ``torchspline._native_ops`` is compiled by the package build (``setup.py``, torch's
``cpp_extension``; ``bash run.sh`` does it in its set-up) and registers the operators
``torch.ops.torchspline.lie_forward`` / ``lie_backward`` / ``lie_jacobians`` / ``rd_forward`` /
``rd_backward`` (and the per-call operators below). Each one runs a whole call — every query of
every trajectory — in C++ with the per-query state on the stack, eight queries side by side in
vector registers (``csrc/lanes.h``), over blocks of queries that torch's intra-op threads take from
a shared counter (a few parallel regions per call, robust to a busy machine). The extension module
also binds the same CPU kernels directly, which the eager path here calls (:func:`_ops`).

:class:`NativeLieKernel` and :class:`NativeRdKernel` implement :class:`~.kernels.SplineKernel` on
these operators and keep the kind's torch kernel beside them for what the operators do not cover:

- knots on another device (CUDA, MPS), dtypes other than float32/float64, orders above 16;
- evaluations that autograd records through the kernel itself: the double backward
  (``create_graph=True``), ``method="product"``/``backward="autograd"``, ``evaluate_segments``;
- tensors wrapped by ``torch.func`` transforms inside the kernel (e.g. the cotangents of ``jacrev``).

The operators themselves have no derivative: the spline's autograd.Function (``._function``)
differentiates them, calling them with grad mode off. A raw call of ``torch.ops.torchspline.*``
that autograd would record (grad mode on, a tensor argument that requires grad) raises a
RuntimeError naming the argument (the operators' Autograd kernel, csrc/ops.cpp) rather than
returning outputs whose gradients would silently be None; there are no Python wrappers of the raw
operators besides the kernel classes here, which route such calls to the torch kernels (and call
the direct bindings only where autograd is not recording through them).

Around them, the per-call work is native too (``csrc/knot_ops.cpp``): :func:`locate` (segment
indices, unit times and the time checks of a whole call in one pass), the knot differences
d_m = Log(X_m⁻¹ X_{m+1}) (``lie_differences``), the retraction Exp(δ)·X̄ of a trainable spline's
knots and of a layer's tangents with its backward (:class:`NativeRetract`), and the knot value
checks (:func:`knot_errors`). Derivatives come out per second: the kernels blend with the
coefficient stack scaled row by row by dt⁻ʳ (:meth:`_NativeKernel.per_second_coefficients`), so
the recursions differentiate in t directly and the backward returns ∂L/∂t. The Jacobian blocks'
K_m = J_r⁻¹(d_m) Adj_{X_{m+1}⁻¹} are computed with torch ops on first use. Without a compiler the
package imports fine and :data:`AVAILABLE` is False (the reason in :data:`UNAVAILABLE_REASON`).
"""

from __future__ import annotations

import importlib
import os
from math import prod
from typing import Any

import torch
from torch import Tensor

from .. import basis
from .._tracing import functorch_wrapped

MAX_ORDER = 16  # orders the operators accept (kMaxOrder in csrc/lie_kernel.h)
GROUP_IDS = {"SO3": 0, "SE3": 1, "SO2": 2, "SE2": 3}
MATRIX_SIZES = {0: 3, 1: 4, 2: 2, 3: 3}  # n of the (n, n) knots, per group id
TANGENT_DIMS = {0: 3, 1: 6, 2: 1, 3: 3}  # D, per group id


def _load() -> tuple[bool, str]:
    if os.environ.get("TORCHSPLINE_NO_NATIVE"):
        return False, "TORCHSPLINE_NO_NATIVE is set"
    try:  # a leaf C++ module that imports nothing of the package; importing it registers torch.ops.torchspline
        importlib.import_module("torchspline._native_ops")
    except ImportError as error:
        return False, f"the extension torchspline._native_ops is not built ({error})"
    return True, ""


AVAILABLE, UNAVAILABLE_REASON = _load()
_DIRECT: Any = importlib.import_module("torchspline._native_ops") if AVAILABLE else None


def _ops():
    """The operators as the native path calls them: bound directly (the extension module's functions,
    ~1 µs per call) in eager code; ``torch.ops.torchspline`` (the dispatcher: fake kernels for
    torch.compile, and the torch.func layers, under which even a plain tensor's ``detach()`` comes
    back wrapped) while torch.compile traces or a torch.func transform is active, and under
    torch.jit.trace (which records dispatcher calls only: a direct call would be baked into the
    trace as constants). The direct functions record nothing for autograd; every caller here runs
    them where autograd is not recording through them."""
    if torch.compiler.is_compiling() or torch._C._are_functorch_transforms_active() or torch.jit.is_tracing():
        return torch.ops.torchspline
    return _DIRECT


HOW_TO_BUILD = (
    "build it with `pip install --no-build-isolation -e .` (or `bash scripts/setup_env.sh`) on a machine with a C++ compiler"
)
_EMPTY = torch.empty(0, dtype=torch.long)


def operators_take(x: Tensor) -> bool:
    """The extension is built and ``x`` is a CPU float32/float64 tensor with values (no torch.func
    wrapper): what every operator here requires of its tensors."""
    return AVAILABLE and x.device.type == "cpu" and x.dtype in (torch.float32, torch.float64) and not functorch_wrapped(x)


def native_ok(x: Tensor, order: int) -> bool:
    """Whether the operators can take knots ``x`` at ``order`` without autograd recording them."""
    return operators_take(x) and order <= MAX_ORDER and not (torch.is_grad_enabled() and x.requires_grad)


class _Batch:
    """The output batch *B' of knots with batch *Bk and times (M,) or (*Bt, M), as the operators take it:
    flattened (Bq, M) start and u, and the maps from output batch entries to knot / time entries."""

    __slots__ = ("shape", "size", "knot_map", "time_map", "start", "u")

    def __init__(self, knot_batch: tuple[int, ...], start: Tensor, u: Tensor) -> None:
        M = start.shape[-1]
        if start.ndim == 1 or tuple(start.shape[:-1]) == knot_batch:
            self.shape, self.knot_map, self.time_map = knot_batch, _EMPTY, _EMPTY
        else:
            times = tuple(start.shape[:-1])
            self.shape = tuple(torch.broadcast_shapes(knot_batch, times))
            self.knot_map = self._map(knot_batch)
            self.time_map = self._map(times)
        self.size = prod(self.shape)
        rows = prod(start.shape[:-1])  # explicit: reshape(-1, 0) is ambiguous for M = 0
        self.start = start.reshape(rows, M).contiguous()
        self.u = u.reshape(rows, M).contiguous()

    def _map(self, side: tuple[int, ...]) -> Tensor:
        padded = (1,) * (len(self.shape) - len(side)) + side
        if padded == self.shape or prod(side) == 1:
            return _EMPTY  # the identity, or the single entry
        return torch.arange(prod(side)).view(padded).expand(self.shape).reshape(-1)

    def view(self, x: Tensor) -> Tensor:
        """(size, M, ...) -> (*B', M, ...)."""
        return x.view(*self.shape, *x.shape[1:])


def locate(grid, t: Tensor, check: bool) -> tuple[Tensor, Tensor]:
    """(start, u) of validated-shape times t on ``grid`` in one native pass; with ``check``, the
    value checks of :meth:`~.grid.TimeGrid.check_time_values` in the same pass, whose messages a
    failure re-raises (the native error only says that some time failed)."""
    try:
        return _ops().locate(
            t.detach(), grid.t0, grid.dt, grid.num_knots, grid.order, grid.t_max, grid.time_slack(t.dtype), check
        )
    except ValueError:
        grid.check_time_values(t)  # raises with the full message
        raise


def knot_errors(group: str, X: Tensor) -> list[float] | None:
    """[non-finite entries, max |RᵀR − I|, min det R, max |last row − [0 … 0 1]|] of knots
    (*B, N, n, n) in one native pass, or None where the operator does not take them."""
    if not operators_take(X):
        return None
    n = X.shape[-1]
    return _ops().lie_check(GROUP_IDS[group], X.detach().reshape(-1, X.shape[-3], n, n).contiguous()).tolist()


class NativeRetract(torch.autograd.Function):
    """X = Exp(δ)·X̄ (X̄ None: Exp(δ)) for δ (*B, N, D) and X̄ (*B, N, n, n) that the operators take;
    one native call forward and one backward (δ's cotangent J_l(δ)ᵀ l from the left cotangent l of
    X). X̄ is a constant (the stored knots): its gradient is not computed. Under
    ``create_graph=True`` the backward is the torch retraction's, differentiable again."""

    @staticmethod
    def forward(group: str, delta: Tensor, base: Tensor | None, torch_retract) -> Tensor:
        D = delta.shape[-1]
        flat = delta.reshape(-1, delta.shape[-2], D).contiguous()
        flat_base = None if base is None else base.reshape(flat.shape[0], flat.shape[1], *base.shape[-2:]).contiguous()
        X = _ops().lie_retract(GROUP_IDS[group], flat, flat_base)
        return X.view(*delta.shape[:-1], *X.shape[-2:])

    @staticmethod
    def setup_context(ctx, inputs, output):
        group, delta, base, torch_retract = inputs
        ctx.group, ctx.torch_retract = group, torch_retract
        ctx.save_for_backward(delta, base, output)

    @staticmethod
    def backward(ctx, grad):
        delta, base, X = ctx.saved_tensors
        if grad is None:
            return None, None, None, None
        if torch.is_grad_enabled():  # create_graph=True: the torch ops' backward, recorded
            with torch.enable_grad():
                (g,) = torch.autograd.grad(ctx.torch_retract(base, delta), delta, grad, create_graph=True)
            return None, g, None, None
        D, n = delta.shape[-1], X.shape[-1]
        rows = delta.shape[-2]
        g = _ops().lie_retract_backward(
            GROUP_IDS[ctx.group], delta.reshape(-1, rows, D).contiguous(), X.reshape(-1, rows, n, n), grad.reshape(-1, rows, n, n)
        )
        return None, g.view(delta.shape), None, None


def retract_applies(delta: Tensor, base: Tensor | None) -> bool:
    """Whether :class:`NativeRetract` takes δ and X̄ (CPU float, X̄ constant, no torch.func transform:
    under one, the torch retraction's plain ops are what the transforms differentiate and map)."""
    return (
        not torch._C._are_functorch_transforms_active()
        and operators_take(delta)
        and (base is None or (not base.requires_grad and base.dtype == delta.dtype and base.device == delta.device))
    )


def highest_present(values) -> int:
    """The largest index r with values[r] not None, or -1 (also used by the torch kernels; a loop,
    since max(..., default=) breaks torch.compile graphs)."""
    top = -1
    for r, v in enumerate(values):
        if v is not None:
            top = r
    return top


class _NativeKernel:
    """What both native kernels share: the kind's torch kernel beside them, and the decision per call
    whether the operators run or the torch kernel does (see the module docstring)."""

    def __init__(self, torch_kernel: Any) -> None:
        self.torch = torch_kernel
        self.order = torch_kernel.order
        self._scaled: dict[tuple, Tensor] = {}

    def _torch_tables(self, tables):
        """The torch kernel's tables: ``tables`` themselves, or made from the knots on first use."""
        if not _is_native(tables):
            return tables
        torch_tables = tables.get("torch")
        if torch_tables is None:
            torch_tables = tables["torch"] = self.torch.prepare(tables["knots"])
        return torch_tables

    @staticmethod
    def _use_torch(tables, *tensors: Tensor | None) -> bool:
        """Torch tables, tensors wrapped by torch.func or traced, or autograd recording through the kernel."""
        return (
            not _is_native(tables)
            or functorch_wrapped(*tensors)
            or (torch.is_grad_enabled() and any(x is not None and x.requires_grad for x in tensors))
        )

    def differentiable(self, knots, start, u, derivatives, method):
        return self.torch.differentiable(knots, start, u, derivatives, method)

    cumulative = True

    def per_second_coefficients(self, rows: int, dtype: torch.dtype, dt: float) -> Tensor:
        """The blending stack (rows, k, k) with row r scaled by dt⁻ʳ: weights differentiated in t,
        so that the recursions give per-second derivatives (cached per rows, dtype and dt)."""
        key = (rows, dtype, dt)
        stack = self._scaled.get(key)
        if stack is None:
            base = basis.coefficient_stack(
                self.order, rows - 1, cumulative=self.cumulative, dtype=torch.float64, device=torch.device("cpu")
            )
            scale = torch.tensor([dt**-r for r in range(rows)], dtype=torch.float64).view(rows, 1, 1)
            stack = (base * scale).to(dtype).contiguous()
            if torch.compiler.is_compiling():  # traced code may not write to the cache (a side effect)
                return stack
            if len(self._scaled) > 64:  # many grids (e.g. a dt search): keep the cache small
                self._scaled.clear()
            self._scaled[key] = stack
        return stack

    def forward_per_second(self, tables, start, u, derivatives, dt):
        """Value and per-second derivatives, or None where the torch kernel serves the call."""
        if self._use_torch(tables, start, u):
            return None
        return self._forward(tables, start, u, derivatives, self.per_second_coefficients(derivatives + 1, u.dtype, dt))

    def backward_per_second(self, tables, start, u, grads, need_t, need_knots, dt):
        """(knot cotangents, ∂L/∂t) from the cotangents of per-second outputs, or None where the
        torch kernel serves the call."""
        if self._use_torch(tables, start, u, *grads):
            return None
        top = highest_present(grads)
        if top < 0:
            return [None] * len(need_knots), None
        return self._backward(tables, start, u, grads, need_t, need_knots, self.per_second_coefficients(top + 2, u.dtype, dt))


def _is_native(tables) -> bool:
    return isinstance(tables, dict) and tables.get("native", False)


class NativeLieKernel(_NativeKernel):
    """The native kernel of a matrix Lie group at one order; ``torch_kernel`` (a
    :class:`~._lie_group.LieGroupKernel`) serves what the operators do not (see the module docstring)."""

    def __init__(self, torch_kernel: Any) -> None:
        super().__init__(torch_kernel)
        self.group = torch_kernel.group
        self.group_id = GROUP_IDS[self.group.name]

    # ---- per-knot tables -----------------------------------------------------------------------
    def prepare(self, knots):
        (X,) = knots
        if not native_ok(X, self.order):
            return self.torch.prepare(knots)
        n = self.group.matrix_size
        flat = X.reshape(-1, X.shape[-3], n, n).contiguous()
        d = _ops().lie_differences(self.group_id, flat)
        return {"native": True, "knots": knots, "X": X, "flat": flat, "d": d}

    def _pullback(self, tables: dict) -> Tensor:
        """K_m = J_r⁻¹(d_m) Adj_{X_{m+1}⁻¹} (Bk, N-1, D, D) for the Jacobian blocks, computed on first use
        (the backward solves with J_r(d_m)ᵀ in C++ instead)."""
        K = tables.get("K")
        if K is None:
            G, X = self.group, tables["flat"]
            K = (G.left_jacobian_inv(-tables["d"]) @ G.adjoint(G.inverse(X[:, 1:]))).contiguous()
            tables["K"] = K
        return K

    # ---- the kernel interface ------------------------------------------------------------------
    def forward(self, tables, start, u, derivatives, keep_state):
        if self._use_torch(tables, start, u):
            return self.torch.forward(self._torch_tables(tables), start, u, derivatives, keep_state)
        coefficients = basis.coefficient_stack(self.order, derivatives, cumulative=True, dtype=u.dtype, device=u.device)
        return self._forward(tables, start, u, derivatives, coefficients), ({} if keep_state else None)

    def _forward(self, tables, start, u, derivatives, coefficients):
        X = tables["X"]
        batch = _Batch(tuple(X.shape[:-3]), start, u)
        outputs = _ops().lie_forward(
            self.group_id, tables["flat"], tables["d"], batch.start, batch.u, coefficients, derivatives,
            batch.size, batch.knot_map, batch.time_map,
        )  # fmt: skip
        return [batch.view(x) for x in outputs]

    def backward(self, tables, start, u, state, grads, need_u, need_knots):
        if self._use_torch(tables, start, u, *grads):
            return self.torch.backward(self._torch_tables(tables), start, u, state, grads, need_u, need_knots)
        top = highest_present(grads)
        if top < 0:
            return [None], None
        coefficients = basis.coefficient_stack(self.order, top + 1, cumulative=True, dtype=u.dtype, device=u.device)
        return self._backward(tables, start, u, grads, need_u, need_knots, coefficients)

    def _backward(self, tables, start, u, grads, need_u, need_knots, coefficients):
        top = highest_present(grads)
        X = tables["X"]
        batch = _Batch(tuple(X.shape[:-3]), start, u)
        grads = list(grads) + [None] * (4 - len(grads))
        g_knots, grad_u = _ops().lie_backward(
            self.group_id, tables["flat"], tables["d"], batch.start, batch.u, coefficients, top, *grads,
            need_u, need_knots[0], batch.size, batch.knot_map, batch.time_map,
        )  # fmt: skip
        g_knots = g_knots.view(X.shape) if need_knots[0] else None
        return [g_knots], (batch.view(grad_u) if need_u else None)

    def jacobians(self, tables, start, u, derivatives):
        if self._use_torch(tables, start, u):
            return self.torch.jacobians(self._torch_tables(tables), start, u, derivatives)
        X = tables["X"]
        batch = _Batch(tuple(X.shape[:-3]), start, u)
        coefficients = basis.coefficient_stack(self.order, derivatives, cumulative=True, dtype=u.dtype, device=u.device)
        blocks = torch.ops.torchspline.lie_jacobians(
            self.group_id, tables["flat"], tables["d"], self._pullback(tables), batch.start, batch.u, coefficients,
            derivatives, batch.size, batch.knot_map, batch.time_map,
        )  # fmt: skip
        return [batch.view(b) for b in blocks]


class NativeRdKernel(_NativeKernel):
    """The native kernel of R^d at one order; ``torch_kernel`` (an :class:`~.rd.RdKernel`) serves
    what the operators do not, and the Jacobian blocks (b_j^(r)(u)·I, a few torch ops)."""

    def prepare(self, knots):
        (P,) = knots
        if not native_ok(P, self.order):
            return self.torch.prepare(knots)
        # The torch kernel's table is the points tensor itself.
        return {"native": True, "knots": knots, "P": P, "torch": P, "flat": P.reshape(-1, *P.shape[-2:]).contiguous()}

    cumulative = False

    def forward(self, tables, start, u, derivatives, keep_state):
        if self._use_torch(tables, start, u):
            return self.torch.forward(self._torch_tables(tables), start, u, derivatives, keep_state)
        coefficients = basis.coefficient_stack(self.order, derivatives, cumulative=False, dtype=u.dtype, device=u.device)
        return self._forward(tables, start, u, derivatives, coefficients), ({} if keep_state else None)

    def _forward(self, tables, start, u, derivatives, coefficients):
        P = tables["P"]
        batch = _Batch(tuple(P.shape[:-2]), start, u)
        outputs = _ops().rd_forward(
            tables["flat"], batch.start, batch.u, coefficients, derivatives, batch.size, batch.knot_map, batch.time_map
        )
        return [batch.view(x) for x in outputs]

    def backward(self, tables, start, u, state, grads, need_u, need_knots):
        if self._use_torch(tables, start, u, *grads):
            return self.torch.backward(self._torch_tables(tables), start, u, state, grads, need_u, need_knots)
        top = highest_present(grads)
        if top < 0:
            return [None], None
        coefficients = basis.coefficient_stack(self.order, top + 1, cumulative=False, dtype=u.dtype, device=u.device)
        return self._backward(tables, start, u, grads, need_u, need_knots, coefficients)

    def _backward(self, tables, start, u, grads, need_u, need_knots, coefficients):
        top = highest_present(grads)
        P = tables["P"]
        batch = _Batch(tuple(P.shape[:-2]), start, u)
        g_points, grad_u = _ops().rd_backward(
            tables["flat"], batch.start, batch.u, coefficients, top, list(grads[: top + 1]), need_u, need_knots[0],
            batch.size, batch.knot_map, batch.time_map,
        )  # fmt: skip
        return [g_points.view(P.shape) if need_knots[0] else None], (batch.view(grad_u) if need_u else None)

    def jacobians(self, tables, start, u, derivatives):
        return self.torch.jacobians(self._torch_tables(tables), start, u, derivatives)


# ---- fake (meta) implementations: shapes only, so torch.compile and FakeTensor tracing see the ops --
# The dispatcher picks the Meta kernel (these functions) as soon as one tensor argument is a meta
# tensor, so each one first checks what the real kernel requires of the tensors' devices and dtypes:
# without that, a meta tensor mixed with CPU tensors would return ``knots.new_empty`` — CPU memory
# never written — as a result.
def _check_fake(op: str, reference: str, tensors: dict[str, Any], floats: tuple[str, ...], longs: tuple[str, ...]) -> None:
    """Every tensor in ``tensors`` (None: an absent optional) on the device of ``tensors[reference]``;
    ``floats`` in its dtype (float32 or float64), ``longs`` int64 (the maps only when not empty, as
    the real kernels ignore an empty map)."""
    ref = tensors[reference]
    device, dtype = ref.device, ref.dtype
    for name, x in tensors.items():
        if x is not None and x.device != device:
            raise RuntimeError(
                f"torchspline::{op}: {name} is on {x.device}, but {reference} is on {device} "
                "(every tensor argument must be on the device of the knots)"
            )
    if dtype not in (torch.float32, torch.float64):
        raise RuntimeError(f"torchspline::{op}: {reference} must be float32 or float64, got {dtype}")
    for name in floats:
        x = tensors[name]
        if x is not None and x.dtype != dtype:
            raise RuntimeError(f"torchspline::{op}: {name} must be {dtype} like {reference}, got {x.dtype}")
    for name in longs:
        x = tensors[name]
        if x.dtype != torch.long and (name == "start" or x.numel() != 0):
            raise RuntimeError(f"torchspline::{op}: {name} must be a long (int64) tensor, got {x.dtype}")


_MAPS = ("start", "knot_batch", "time_batch")

if AVAILABLE:

    @torch.library.register_fake("torchspline::lie_forward")
    def _lie_forward_fake(group, knots, differences, start, u, coefficients, derivatives, batch, knot_batch, time_batch):
        tensors = dict(knots=knots, differences=differences, start=start, u=u, coefficients=coefficients,
                       knot_batch=knot_batch, time_batch=time_batch)  # fmt: skip
        _check_fake("lie_forward", "knots", tensors, ("differences", "u", "coefficients"), _MAPS)
        n, D, M = knots.shape[-1], differences.shape[-1], start.shape[-1]
        return [knots.new_empty(batch, M, n, n)] + [knots.new_empty(batch, M, D) for _ in range(derivatives)]

    @torch.library.register_fake("torchspline::lie_backward")
    def _lie_backward_fake(group, knots, differences, start, u, coefficients, top, grad_value, grad_velocity,
                           grad_acceleration, grad_jerk, need_u, need_knots, batch, knot_batch, time_batch):  # fmt: skip
        tensors = dict(knots=knots, differences=differences, start=start, u=u, coefficients=coefficients,
                       grad_value=grad_value, grad_velocity=grad_velocity, grad_acceleration=grad_acceleration,
                       grad_jerk=grad_jerk, knot_batch=knot_batch, time_batch=time_batch)  # fmt: skip
        floats = ("differences", "u", "coefficients", "grad_value", "grad_velocity", "grad_acceleration", "grad_jerk")
        _check_fake("lie_backward", "knots", tensors, floats, _MAPS)
        g_knots = knots.new_empty(knots.shape) if need_knots else knots.new_empty(0)
        return g_knots, (u.new_empty(batch, start.shape[-1]) if need_u else u.new_empty(0))

    @torch.library.register_fake("torchspline::lie_jacobians")
    def _lie_jacobians_fake(
        group, knots, differences, pullback, start, u, coefficients, derivatives, batch, knot_batch, time_batch
    ):
        tensors = dict(knots=knots, differences=differences, pullback=pullback, start=start, u=u,
                       coefficients=coefficients, knot_batch=knot_batch, time_batch=time_batch)  # fmt: skip
        _check_fake("lie_jacobians", "knots", tensors, ("differences", "pullback", "u", "coefficients"), _MAPS)
        k, D, M = coefficients.shape[-1], differences.shape[-1], start.shape[-1]
        return [knots.new_empty(batch, M, k, D, D) for _ in range(derivatives + 1)]

    @torch.library.register_fake("torchspline::locate")
    def _locate_fake(t, t0, dt, num_knots, order, t_max, slack, check):
        if t.dtype not in (torch.float32, torch.float64):
            raise RuntimeError(f"torchspline::locate: t must be float32 or float64, got {t.dtype}")
        return t.new_empty(t.shape, dtype=torch.long), t.new_empty(t.shape)

    @torch.library.register_fake("torchspline::lie_retract")
    def _lie_retract_fake(group, delta, base):
        _check_fake("lie_retract", "delta", dict(delta=delta, base=base), ("base",), ())
        n = MATRIX_SIZES[group]
        return delta.new_empty(*delta.shape[:-1], n, n)

    @torch.library.register_fake("torchspline::lie_retract_backward")
    def _lie_retract_backward_fake(group, delta, knots, grad):
        _check_fake("lie_retract_backward", "delta", dict(delta=delta, knots=knots, grad=grad), ("knots", "grad"), ())
        return delta.new_empty(delta.shape)

    @torch.library.register_fake("torchspline::lie_differences")
    def _lie_differences_fake(group, knots):
        _check_fake("lie_differences", "knots", dict(knots=knots), (), ())
        return knots.new_empty(knots.shape[0], knots.shape[1] - 1, TANGENT_DIMS[group])

    @torch.library.register_fake("torchspline::lie_check")
    def _lie_check_fake(group, knots):
        _check_fake("lie_check", "knots", dict(knots=knots), (), ())
        return knots.new_empty(4, dtype=torch.float64)

    @torch.library.register_fake("torchspline::rd_forward")
    def _rd_forward_fake(points, start, u, coefficients, derivatives, batch, knot_batch, time_batch):
        tensors = dict(points=points, start=start, u=u, coefficients=coefficients, knot_batch=knot_batch, time_batch=time_batch)
        _check_fake("rd_forward", "points", tensors, ("u", "coefficients"), _MAPS)
        return [points.new_empty(batch, start.shape[-1], points.shape[-1]) for _ in range(derivatives + 1)]

    @torch.library.register_fake("torchspline::rd_backward")
    def _rd_backward_fake(points, start, u, coefficients, top, grads, need_u, need_knots, batch, knot_batch, time_batch):
        cotangents = {f"grads[{r}]": g for r, g in enumerate(grads)}
        tensors = dict(points=points, start=start, u=u, coefficients=coefficients, knot_batch=knot_batch,
                       time_batch=time_batch, **cotangents)  # fmt: skip
        _check_fake("rd_backward", "points", tensors, ("u", "coefficients", *cotangents), _MAPS)
        g_points = points.new_empty(points.shape) if need_knots else points.new_empty(0)
        return g_points, (u.new_empty(batch, start.shape[-1]) if need_u else u.new_empty(0))
