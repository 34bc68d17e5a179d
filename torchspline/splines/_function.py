"""The autograd.Function behind every spline evaluation with an analytic backward.

Forward runs the kernel (:class:`~.kernels.SplineKernel`, the O(k) recurrences) without recording
a graph and keeps what its reverse recursion needs. Backward maps the output cotangents to the knots
and to the query times with the kernel's analytic vector–Jacobian product (O(k) per query plus O(N)
per knot), so the autograd graph of an output is this one node and its inputs.

Double backward: when autograd asks for a differentiable backward (``create_graph=True``, so grad
mode is on inside backward), the per-knot tables and the kernel's intermediates are recomputed from
the saved inputs with differentiable torch ops and the same analytic backward runs on them; every op
in it is an ordinary differentiable torch op, so second derivatives are exact (checked by
gradgradcheck).
"""

from __future__ import annotations

from typing import Any

import torch
from torch import Tensor


class SplineEvaluate(torch.autograd.Function):
    """outputs = kernel(knots, t): value and per-second derivatives 1..R.

    Inputs: the kernel, the time grid, the kernel's per-knot tables of the knots (computed without
    grad), R, the segment indices ``start`` (long, from validated t), the query times ``t`` and the
    knot tensors.
    """

    @staticmethod
    def forward(ctx, kernel, grid, tables: Any, derivatives: int, start: Tensor, t: Tensor, *knots: Tensor):
        u = grid.normalized_time(t, start)
        outputs, state = kernel.forward(tables, start, u, derivatives, True)
        ctx.kernel, ctx.grid, ctx.tables = kernel, grid, tables
        ctx.derivatives, ctx.start, ctx.state, ctx.u = derivatives, start, state, u
        ctx.save_for_backward(t, *knots)
        ctx.set_materialize_grads(False)
        return tuple(grid.per_second(outputs))

    @staticmethod
    def backward(ctx, *grads):
        kernel, grid, start = ctx.kernel, ctx.grid, ctx.start
        t, *knots = ctx.saved_tensors
        # Cotangents of per-second outputs -> cotangents of the u-derivatives (d/dt^r = d/du^r / dt^r).
        grads = [g if g is None or r == 0 else g / grid.dt**r for r, g in enumerate(grads)]
        if torch.is_grad_enabled():  # create_graph=True: rebuild the intermediates differentiably
            tables = kernel.prepare(tuple(knots))
            u = grid.normalized_time(t, start)
            _, state = kernel.forward(tables, start, u, ctx.derivatives, True)
        else:
            tables, u, state = ctx.tables, ctx.u, ctx.state
        need_u, need_knots = ctx.needs_input_grad[5], tuple(ctx.needs_input_grad[6:])
        knot_grads, grad_u = kernel.backward(tables, start, u, state, grads, need_u, need_knots)
        grad_t = grad_u / grid.dt if need_u and grad_u is not None else None
        return (None, None, None, None, None, grad_t, *knot_grads)
