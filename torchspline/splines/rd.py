"""Uniform B-splines in R^d (paper 000 eq. 17, 19; Qin 2000)."""

from __future__ import annotations

import torch
from torch import Tensor

from .. import _validation as V
from .. import basis
from .base import UniformSpline, gather_windows, scatter_windows, sum_to_batch


class RdSpline(UniformSpline):
    """A batch of uniform B-splines of order k in R^d.

    p(u) = [p_i … p_{i+k-1}] M^(k) [1, u, …, u^{k-1}]ᵀ, identical to
    ``scipy.interpolate.BSpline`` on the knot vector t0 + dt·(arange(N + k) - (k - 1)) with degree
    k - 1. Derivatives are plain dp/dt, d²p/dt², d³p/dt³.

    Args:
        knots: (*B, N, d) control points, float32 or float64, N ≥ order. May carry an autograd graph.
        order: k ≥ 2. dt: knot spacing (> 0, seconds). t0: time of knot 0.
        trainable: add the parameter ``delta`` (*B, N, d), knots = base_knots + δ (default: unless
            the knots require grad).

    ``method="recursive"`` blends the k control points directly (eq. 17); ``method="product"``
    uses the cumulative form p_i + Σ_j λ_j(u) (p_{i+j} - p_{i+j-1}) (eq. 19), an algebraically
    independent route kept so every spline kind accepts both methods. The analytic backward is the
    transposed blend: ∂L/∂p_{i+j} += Σ_r b_j^(r)(u) ∂L/∂p^(r), ∂L/∂u = Σ_r Σ_j b_j^(r+1)(u) p_{i+j}·∂L/∂p^(r).
    """

    knot_trailing_ndim = 1

    def __init__(
        self, knots: Tensor, order: int = 4, dt: float = 1.0, t0: float = 0.0, trainable: bool | None = None
    ) -> None:
        super().__init__(order, dt, t0)
        knots = V.check_tensor(knots, "knots")
        if knots.ndim < 2:
            raise ValueError(f"knots must have shape (*B, N, d), got {tuple(knots.shape)}")
        V.check_knot_shape(knots, "knots", (knots.shape[-1],), self.order)  # N >= order
        V.check_finite(knots.detach(), "knots")
        self._dim = knots.shape[-1]
        self._init_knot_storage(knots, trainable)

    @property
    def tangent_dim(self) -> int:
        return self._dim

    def _retract(self, base: Tensor, delta: Tensor) -> Tensor:
        return base + delta

    def _extrapolate(self, previous: Tensor, last: Tensor, steps: Tensor) -> Tensor:
        # p_{N-1+j} = p_{N-1} + j (p_{N-1} - p_{N-2}): the last control-point step, continued.
        return last + steps[:, None] * (last - previous)

    def _evaluate_segments(self, knots, start, u, derivatives, method):
        (P,) = knots
        cumulative = method == "product"
        w = basis.weights(u, self.order, derivatives, cumulative=cumulative)  # (..., M, R+1, k)
        window = gather_windows(P, start, self.order, 1)  # (*B, M, k, d)
        if cumulative:
            # Rows [p_i, d_1, …, d_{k-1}] with d_j = p_{i+j} - p_{i+j-1}.
            window = torch.cat((window[..., :1, :], window.diff(dim=-2)), dim=-2)
        return [(w[..., r : r + 1, :] @ window).squeeze(-2) for r in range(derivatives + 1)]

    def _kernel_forward(self, knots, start, u, derivatives, keep_state):
        (P,) = knots
        w = basis.weights(u, self.order, derivatives + (1 if keep_state else 0), cumulative=False)
        window = gather_windows(P, start, self.order, 1)  # (*B, M, k, d)
        outputs = [(w[..., r : r + 1, :] @ window).squeeze(-2) for r in range(derivatives + 1)]
        return outputs, ({"w": w, "window": window} if keep_state else None)

    def _kernel_backward(self, knots, start, u, state, grads, need_u, need_knots):
        (P,) = knots
        w, window = state["w"], state["window"]
        g_window = grad_u = None
        for r, g in enumerate(grads):
            if g is None:
                continue
            if need_knots[0]:
                term = w[..., r, :, None] * g.unsqueeze(-2)  # (*B, M, k, d)
                g_window = term if g_window is None else g_window + term
            if need_u:
                du = ((window @ g.unsqueeze(-1)).squeeze(-1) * w[..., r + 1, :]).sum(-1)
                grad_u = du if grad_u is None else grad_u + du
        if g_window is None:
            return [None], grad_u
        g_knots = sum_to_batch(scatter_windows(g_window, start, self.num_knots, 1), self.batch_shape, 2)
        return [g_knots], grad_u

    def _kernel_jacobians(self, knots, start, u, derivatives):
        (P,) = knots
        w = basis.weights(u, self.order, derivatives, cumulative=False)  # (..., M, R+1, k)
        batch = torch.broadcast_shapes(self.batch_shape + (1,), start.shape)[:-1]
        eye = torch.eye(self._dim, dtype=P.dtype, device=P.device)
        return [
            (w[..., r, :, None, None] * eye).expand(*batch, *w.shape[-3:-2], self.order, self._dim, self._dim)
            for r in range(derivatives + 1)
        ]
