"""The autograd.Function behind every spline evaluation with an analytic backward.

Forward runs the kernel (:class:`~.kernels.SplineKernel`, the O(k) recurrences) without recording
a graph. Backward maps the output cotangents to the knots and to the query times with the kernel's
analytic vector–Jacobian product (O(k) per query plus O(N) per knot), recomputing the per-query
intermediates (the kernels keep nothing per query), so the autograd graph of an output is this one
node and its inputs.

Double backward: when autograd asks for a differentiable backward (``create_graph=True``, so grad
mode is on inside backward), the per-knot tables and the kernel's intermediates are recomputed from
the saved inputs with differentiable torch ops and the same analytic backward runs on them; every op
in it is an ordinary differentiable torch op, so second derivatives are exact (checked by
gradgradcheck). The native kernels hand such calls to the torch kernels.

``torch.func``: the Function has the ``forward`` / ``setup_context`` form that the transforms need.
Under a transform the per-knot tables are computed inside ``forward`` (``tables=None``), from the
tensors the transform unwrapped. ``grad``, ``vjp`` and ``jacrev`` differentiate it through the
analytic backward; ``vmap`` has its own rule (:meth:`SplineEvaluate.vmap`): the mapped dimension
becomes one more leading batch dimension of the knots and times, so a vmapped call is one batched
call of the kernel. Forward mode (``jvp``, ``jacfwd``) raises: use ``backward="autograd"`` or
:meth:`~.base.UniformSpline.evaluate_segments`, which are plain torch ops.
"""

from __future__ import annotations

from typing import Any

import torch
from torch import Tensor

from .._tracing import functorch_wrapped
from .kernels import backward_per_second, forward_per_second

FORWARD_MODE_MESSAGE = (
    "forward-mode AD (torch.func.jvp / jacfwd, torch.autograd.forward_ad) does not go through the analytic "
    "backward of spline.evaluate; evaluate with backward='autograd' (plain torch ops, forward mode works), or "
    "use reverse mode (torch.func.jacrev / vjp / grad)"
)


class SplineEvaluate(torch.autograd.Function):
    """outputs = kernel(knots, t): value and per-second derivatives 1..R.

    Inputs: the kernel, the time grid, the kernel's per-knot tables of the knots (computed without
    grad; None: compute them here), R, ``trailing`` (per knot tensor, how many dims follow its batch
    dims), the segment indices ``start`` and unit times ``u`` (no graph; None: computed here) of
    the validated query times ``t``, and the knot tensors.
    """

    @staticmethod
    def forward(
        kernel, grid, tables: Any, derivatives: int, trailing: tuple[int, ...], start: Tensor, u, t: Tensor, *knots: Tensor
    ):
        if tables is None:  # under a torch.func transform: these are the unwrapped tensors
            grid.check_time_values(t)
            tables = kernel.prepare(knots)
        if u is None:
            u = grid.normalized_time(t, start)
        return tuple(forward_per_second(kernel, tables, start, u, derivatives, grid.dt))

    @staticmethod
    def setup_context(ctx, inputs, output):
        kernel, grid, tables, derivatives, trailing, start, u, t, *knots = inputs
        ctx.kernel, ctx.grid, ctx.tables, ctx.trailing = kernel, grid, tables, trailing
        ctx.save_for_backward(start, u, t, *knots)
        ctx.set_materialize_grads(False)

    @staticmethod
    def backward(ctx, *grads):
        kernel, grid = ctx.kernel, ctx.grid
        start, u, t, *knots = ctx.saved_tensors
        need_t, need_knots = ctx.needs_input_grad[7], tuple(ctx.needs_input_grad[8:])
        none = (None,) * 7
        if functorch_wrapped(*grads, t, *knots):
            # Cotangents from a torch.func transform (vmap(grad(f)), jacrev): one batched reverse call.
            present = tuple(g is not None for g in grads)
            given = tuple(g for g in grads if g is not None)
            results = SplineVJP.apply(kernel, grid, need_t, need_knots, present, ctx.trailing, start, t, *knots, *given)
            grad_t, *knot_grads = (x if x.numel() else None for x in results)
            return (*none, grad_t if need_t else None, *knot_grads)
        # create_graph=True (grad mode on): rebuild the tables and u differentiably; under torch.func: from the saved knots.
        tables = ctx.tables
        if tables is None or torch.is_grad_enabled():
            tables = kernel.prepare(tuple(knots))
        if u is None or torch.is_grad_enabled():
            u = grid.normalized_time(t, start)
        knot_grads, grad_t = backward_per_second(kernel, tables, start, u, grads, need_t, need_knots, grid.dt)
        return (*none, grad_t, *knot_grads)

    @staticmethod
    def jvp(ctx, *tangents):
        raise NotImplementedError(FORWARD_MODE_MESSAGE)

    @staticmethod
    def vmap(info, in_dims, kernel, grid, tables, derivatives, trailing, start, u, t, *knots):
        """One batched call: the mapped dim of each input becomes a new leading batch dim.

        Inputs that are not mapped keep their shape and broadcast (batch dims align on the right).
        u is recomputed from the mapped times inside the call.
        """
        mapped = _Mapped(info.batch_size, trailing, knots, in_dims[8:], t, in_dims[7])
        knots = mapped.knots(knots, in_dims[8:], expand=False)
        t, start = mapped.times(t, in_dims[7], start, in_dims[5])
        outputs = SplineEvaluate.apply(kernel, grid, None, derivatives, trailing, start, None, t, *knots)
        return outputs, tuple(0 for _ in outputs)


class TracedSplineEvaluate(torch.autograd.Function):
    """:class:`SplineEvaluate` as torch.compile traces it: the same forward and backward, without
    the ``jvp`` and ``vmap`` rules (dynamo refuses a Function that defines a custom ``jvp``). The
    per-knot tables are computed inside ``forward`` (``tables=None``) from the traced knots, and
    the native operators enter the graph through their fake implementations."""

    forward = staticmethod(SplineEvaluate.forward)
    setup_context = staticmethod(SplineEvaluate.setup_context)
    backward = staticmethod(SplineEvaluate.backward)


class SplineVJP(torch.autograd.Function):
    """The analytic backward as a function of (start, t, knots, cotangents), for cotangents that a
    torch.func transform maps (per-sample gradients, jacrev): its vmap rule turns the mapped dim into
    a batch dim of the knots, so that each sample gets its own knot gradient from one kernel call.

    Returns (∂L/∂t, *∂L/∂knots); entries that were not asked for are empty tensors.
    """

    @staticmethod
    def forward(kernel, grid, need_u, need_knots, present, trailing, start, t, *rest):
        knots, given = rest[: len(trailing)], iter(rest[len(trailing) :])
        grads = [next(given) if p else None for p in present]
        grid.check_time_values(t)
        tables = kernel.prepare(tuple(knots))
        u = grid.normalized_time(t, start)
        knot_grads, grad_t = backward_per_second(kernel, tables, start, u, grads, need_u, need_knots, grid.dt)
        empty = t.new_empty(0)
        return (empty if grad_t is None else grad_t, *(empty if g is None else g for g in knot_grads))

    @staticmethod
    def setup_context(ctx, inputs, output):
        pass

    @staticmethod
    def backward(ctx, *grads):
        raise NotImplementedError("double backward through spline.evaluate under torch.func transforms is not supported")

    @staticmethod
    def vmap(info, in_dims, kernel, grid, need_u, need_knots, present, trailing, start, t, *rest):
        n = len(trailing)
        knots, grads, knot_dims, grad_dims = rest[:n], rest[n:], in_dims[8 : 8 + n], in_dims[8 + n :]
        mapped = _Mapped(info.batch_size, trailing, knots, knot_dims, t, in_dims[7])
        knots = mapped.knots(knots, knot_dims, expand=True)  # every sample has its own knot gradient
        t, start = mapped.times(t, in_dims[7], start, in_dims[6])
        value_dims = trailing[0] - 1  # the value's trailing dims (matrix: 2, point: 1); derivatives: 1
        outputs = [r for r, p in enumerate(present) if p]
        grads = tuple(mapped.output(g, d, value_dims if r == 0 else 1) for g, d, r in zip(grads, grad_dims, outputs))
        results = SplineVJP.apply(kernel, grid, need_u, need_knots, present, trailing, start, t, *knots, *grads)
        return results, tuple(0 if x.numel() else None for x in results)


def _sample_shape(x: Tensor, dim: int | None) -> tuple[int, ...]:
    shape = list(x.shape)
    if dim is not None:
        del shape[dim]
    return tuple(shape)


class _Mapped:
    """Shapes for a vmap rule: the mapped dim (size V) becomes the leading batch dim, and each mapped
    input gets singleton dims so that its own batch dims line up with one sample's output batch."""

    def __init__(self, size: int, trailing, knots, knot_dims, t: Tensor, t_dim: int | None) -> None:
        self.size = size
        self.knot_batch = [_sample_shape(x, d)[: x.ndim - (d is not None) - n] for x, d, n in zip(knots, knot_dims, trailing)]
        self.time_batch = _sample_shape(t, t_dim)[:-1]
        self.batch = tuple(torch.broadcast_shapes(*self.knot_batch, self.time_batch))  # one sample's output batch

    def lead(self, x: Tensor, dim: int | None, own: tuple[int, ...], expand: bool = False) -> Tensor:
        """(V, 1, …, 1, *own, …) with len(batch) dims after V; an unmapped x is kept (it broadcasts)
        unless ``expand``."""
        if dim is None:
            if not expand:
                return x
            x, dim = x.expand(self.size, *x.shape), 0
        x = x.movedim(dim, 0)
        return x.reshape(self.size, *((1,) * (len(self.batch) - len(own))), *x.shape[1:])

    def knots(self, knots, dims, expand: bool) -> tuple[Tensor, ...]:
        return tuple(self.lead(x, d, b, expand) for x, d, b in zip(knots, dims, self.knot_batch))

    def times(self, t: Tensor, t_dim: int | None, start: Tensor, start_dim: int | None) -> tuple[Tensor, Tensor]:
        """The query times and segment indices, led alike (the kernels take them with one shape)."""
        t, start = self.lead(t, t_dim, self.time_batch), self.lead(start, start_dim, self.time_batch)
        if t.shape != start.shape:  # one of them mapped, the other shared
            t, start = (x.contiguous() for x in torch.broadcast_tensors(t, start))
        return t, start

    def output(self, g: Tensor, dim: int | None, value_dims: int) -> Tensor:
        own = _sample_shape(g, dim)[: g.ndim - (dim is not None) - 1 - value_dims]
        return self.lead(g, dim, own, expand=True)
