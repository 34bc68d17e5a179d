"""Residual Jacobians from torch's forward-mode autograd (``torch.func.jacfwd``), the baseline that
the analytic blocks of :mod:`.residuals` are compared with.

A dense Jacobian w.r.t. all N knots would cost O(M·N). Instead the knots are coloured by their index
mod k: each residual touches k consecutive knots, exactly one of each colour, so perturbing every
knot of colour c by the same tangent c-th input gives, for each residual, the column of its own
knot of that colour. ``jacfwd`` over the k·D colour inputs plus the E extra parameters therefore
yields all Jacobian blocks at once (Curtis–Powell–Reid compression).

The spline is evaluated through plain torch ops (:meth:`~torchspline.UniformSpline.evaluate_segments`
on :meth:`~torchspline.UniformSpline.stepped_knot_tensors`), so both derivative formulations can be
differentiated: the recursive one and the product rule (``method``). Extra parameters enter through
their retraction (:mod:`.parameters`), so the Jacobians are w.r.t. the solver's tangent steps.
"""

from __future__ import annotations

import torch
from torch import Tensor

from ..splines import UniformSpline
from .parameters import Euclidean, ParameterSpace
from .residuals import Linearization, Residual


def linearize(
    residual: Residual,
    spline: UniformSpline,
    params: dict[str, Tensor],
    method: str = "recursive",
    spaces: dict[str, ParameterSpace] | None = None,
) -> Linearization:
    """Residuals and Jacobian blocks of one residual block by ``torch.func.jacfwd`` (see the module docstring).

    The parameter Jacobians are w.r.t. each parameter's tangent step h (``spaces``, default
    Euclidean): the prediction is differentiated through ``space.retract(value, h)`` at h = 0.
    """
    kind = residual.check(spline, params)
    k, D, N = spline.order, spline.tangent_dim, spline.num_knots
    names = residual.parameter_names()
    with torch.no_grad():
        start = spline.segment_start(residual.spline_times(spline, params))
    colour = torch.arange(N, device=spline.device) % k
    derivatives = residual.derivatives

    spaces = {n: (spaces or {}).get(n, Euclidean()) for n in names}

    def predict(c: Tensor, *steps: Tensor) -> Tensor:
        knots = spline.stepped_knot_tensors(c[colour])
        p = {**params, **{n: spaces[n].retract(params[n], h) for n, h in zip(names, steps)}}
        t = residual.times.to(spline.dtype)
        shift = residual._time_shift(p)
        if shift is not None:
            t = t + shift.to(t.dtype)
        out = spline.evaluate_segments(knots, start, spline.normalized_time(t, start), derivatives, method)
        return residual.predict(out, kind, p)

    c0 = torch.zeros(k, D, dtype=spline.dtype, device=spline.device)
    extras0 = tuple(params[n].new_zeros(spaces[n].tangent_dim(params[n])) for n in names)
    jac = torch.func.jacfwd(predict, argnums=tuple(range(1 + len(names))))(c0, *extras0)
    with torch.no_grad():
        r = predict(c0, *extras0)
    Jc = jac[0]  # (M, m, k colours, D)
    block_colour = (start.unsqueeze(1) + torch.arange(k, device=start.device)) % k  # (M, k)
    index = block_colour[:, None, :, None].expand(-1, Jc.shape[1], -1, D)
    knot = torch.gather(Jc, 2, index).permute(0, 2, 1, 3)  # (M, k, m, D)
    return Linearization(
        r, start, knot, dict(zip(names, jac[1:])), residual.information.to(r.dtype), parameter_jacobians_in_tangent=True
    )
