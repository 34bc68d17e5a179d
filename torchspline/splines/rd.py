"""Uniform B-splines in R^d (paper 000 eq. 17, 19; Qin 2000)."""

from __future__ import annotations

import torch
from torch import Tensor

from .. import _validation as V
from .. import basis
from .base import UniformSpline, gather_windows


class RdSpline(UniformSpline):
    """A batch of uniform B-splines of order k in R^d.

    p(u) = [p_i … p_{i+k-1}] M^(k) [1, u, …, u^{k-1}]ᵀ, identical to
    ``scipy.interpolate.BSpline`` on the knot vector t0 + dt·(arange(N + k) - (k - 1)) with degree
    k - 1. Derivatives are plain dp/dt, d²p/dt², d³p/dt³.

    Args:
        knots: (*B, N, d) control points, float32 or float64, N ≥ order.
        order: k ≥ 2.
        dt: knot spacing (> 0, seconds). t0: time of knot 0.

    ``method="recursive"`` blends the k control points directly (eq. 17); ``method="product"``
    uses the cumulative form p_i + Σ_j λ_j(u) (p_{i+j} - p_{i+j-1}) (eq. 19), an algebraically
    independent route kept so every spline kind accepts both methods.
    """

    def __init__(self, knots: Tensor, order: int = 4, dt: float = 1.0, t0: float = 0.0) -> None:
        super().__init__(order, dt, t0)
        knots = V.check_tensor(knots, "knots")
        if knots.ndim < 2:
            raise ValueError(f"knots must have shape (*B, N, d), got {tuple(knots.shape)}")
        V.check_knot_shape(knots, "knots", (knots.shape[-1],), self.order)
        V.check_finite(knots, "knots")
        self.register_buffer("_knots", knots)

    @property
    def knots(self) -> Tensor:
        """(*B, N, d) control points."""
        return self._knots

    @property
    def num_knots(self) -> int:
        return self._knots.shape[-2]

    @property
    def batch_shape(self) -> tuple[int, ...]:
        return tuple(self._knots.shape[:-2])

    @property
    def dtype(self) -> torch.dtype:
        return self._knots.dtype

    @property
    def device(self) -> torch.device:
        return self._knots.device

    def _evaluate_segments(self, start: Tensor, u: Tensor, derivatives: int, method: str) -> list[Tensor]:
        cumulative = method == "product"
        w = basis.weights(u, self.order, derivatives, cumulative=cumulative)  # (..., M, R+1, k)
        window = gather_windows(self._knots, start, self.order, 1)  # (*B, M, k, d)
        if cumulative:
            # Rows [p_i, d_1, …, d_{k-1}] with d_j = p_{i+j} - p_{i+j-1}.
            window = torch.cat((window[..., :1, :], window.diff(dim=-2)), dim=-2)
        return [(w[..., r : r + 1, :] @ window).squeeze(-2) for r in range(derivatives + 1)]
