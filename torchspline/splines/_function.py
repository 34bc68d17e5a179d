"""The autograd.Function behind every spline evaluation with an analytic backward.

Forward runs the kind's kernel (the O(k) recurrences) without recording a graph and keeps the
intermediates its reverse recursion needs. Backward maps the output cotangents to the knots and to
the query times with the kind's analytic vector–Jacobian product (O(k) per query plus O(N) per
knot), so the autograd graph of an output is this one node and its inputs.

Double backward: when autograd asks for a differentiable backward (``create_graph=True``, so grad
mode is on inside backward), the intermediates are recomputed from the saved inputs with
differentiable torch ops and the same analytic backward runs on them; every op in it is an
ordinary differentiable torch op, so second derivatives are exact (checked by gradgradcheck).
"""

from __future__ import annotations

import torch
from torch import Tensor


class SplineEvaluate(torch.autograd.Function):
    """outputs = spline kernel(knots, t): value and per-second derivatives 1..R.

    Inputs: the spline module (for its kernel and time grid), R, the segment indices ``start``
    (long, from validated t), the query times ``t`` and the knot tensors.
    """

    @staticmethod
    def forward(ctx, spline, derivatives: int, start: Tensor, t: Tensor, *knots: Tensor):
        u = spline.normalized_time(t, start)
        outputs, state = spline._kernel_forward(knots, start, u, derivatives, True)
        ctx.spline, ctx.derivatives, ctx.start, ctx.state, ctx.u = spline, derivatives, start, state, u
        ctx.save_for_backward(t, *knots)
        ctx.set_materialize_grads(False)
        return tuple(spline._per_second(outputs))

    @staticmethod
    def backward(ctx, *grads):
        spline, start = ctx.spline, ctx.start
        t, *knots = ctx.saved_tensors
        # Cotangents of per-second outputs -> cotangents of the u-derivatives (d/dt^r = d/du^r / dt^r).
        grads = [g if g is None or r == 0 else g / spline.dt**r for r, g in enumerate(grads)]
        if torch.is_grad_enabled():  # create_graph=True: rebuild the intermediates differentiably
            u = spline.normalized_time(t, start)
            _, state = spline._kernel_forward(tuple(knots), start, u, ctx.derivatives, True)
        else:
            u, state = ctx.u, ctx.state
        need_u, need_knots = ctx.needs_input_grad[3], tuple(ctx.needs_input_grad[4:])
        knot_grads, grad_u = spline._kernel_backward(tuple(knots), start, u, state, grads, need_u, need_knots)
        grad_t = grad_u / spline.dt if need_u and grad_u is not None else None
        return (None, None, None, grad_t, *knot_grads)
