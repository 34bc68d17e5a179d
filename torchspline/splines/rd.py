"""Uniform B-splines in R^d (Sommer et al. eq. 17, 19; Qin 2000): the kind, its kernel and the spline."""

from __future__ import annotations

import torch
from torch import Tensor

from .. import _validation as V
from .. import basis
from . import _native
from .base import KnotTensorSpline, gather_windows, scatter_windows, sum_to_batch
from .kind import SplineKind, eye_like, register_kind


class RdKind(SplineKind):
    """R^d: knots and values (..., d), tangent = the vector itself, plain derivatives."""

    name = "rd"
    euclidean = True

    def __init__(self, dim: int) -> None:
        if isinstance(dim, bool) or not isinstance(dim, int) or dim < 1:
            raise ValueError(f"an R^d spline needs dim = d ≥ 1, got {dim!r}")
        self.tangent_dim = self.position_dim = dim
        self.value_shape = (dim,)
        self.position_slice = slice(0, dim)

    def make_spline(self, knots, order=4, dt=1.0, t0=0.0, trainable=None):
        return RdSpline(knots, order, dt, t0, trainable)

    def from_tangents(self, tangents: Tensor) -> Tensor:
        return tangents

    def make_kernel(self, order: int, backend: str):
        kernel = RdKernel(order, self.tangent_dim)  # "torch" and "compiled" alike: a small blend, not compiled
        return _native.NativeRdKernel(kernel) if backend == "native" else kernel

    def retract(self, knots: Tensor, delta: Tensor) -> Tensor:
        return knots + delta

    def extrapolate(self, previous: Tensor, last: Tensor, steps: Tensor) -> Tensor:
        # p_{N-1+j} = p_{N-1} + j (p_{N-1} - p_{N-2}): the last control-point step, continued.
        return last + steps[:, None] * (last - previous)

    def position(self, value):
        return value

    def error(self, value, reference):
        return value - reference

    def error_jacobian(self, error):
        return eye_like(error, self.tangent_dim)

    def left_velocity(self, value, velocity):
        return velocity

    def position_rate(self, value, velocity):
        return velocity

    def position_jacobian(self, value, value_blocks):
        return value_blocks

    def finite_velocity(self, first, second, h):
        return (second - first) / h[..., None]

    def options(self) -> dict:
        return {"dim": self.tangent_dim}

    def describe_value(self) -> str:
        return f"(M, {self.tangent_dim})"

    def __repr__(self) -> str:
        return f"RdKind(dim={self.tangent_dim})"


# One kind object per d (kernels are cached per kind); a plain dict rather than functools.cache,
# which torch.compile would trace through with a warning.
_RD_KINDS: dict[int, RdKind] = {}


def rd_kind(dim: object) -> RdKind:
    """The R^d kind (one object per d); ValueError unless d is an int ≥ 1."""
    if isinstance(dim, bool) or not isinstance(dim, int) or dim < 1:
        raise ValueError(f"an R^d spline needs dim = d ≥ 1, got {dim!r}")
    kind = _RD_KINDS.get(dim)
    if kind is None:
        kind = _RD_KINDS[dim] = RdKind(dim)
    return kind


register_kind("rd", rd_kind)


class RdKernel:
    """Blending of the k control points: p^(r)(u) = Σ_j b_j^(r)(u) p_{i+j}.

    The analytic backward is the transposed blend: ∂L/∂p_{i+j} += Σ_r b_j^(r)(u) ∂L/∂p^(r),
    ∂L/∂u = Σ_r Σ_j b_j^(r+1)(u) p_{i+j}·∂L/∂p^(r). The Jacobian blocks are b_j^(r)(u)·I.
    """

    def __init__(self, order: int, dim: int) -> None:
        self.order, self.dim = order, dim

    def prepare(self, knots):
        (P,) = knots
        return P

    def forward(self, tables, start, u, derivatives, keep_state):
        P = tables
        w = basis.weights(u, self.order, derivatives + (1 if keep_state else 0), cumulative=False)
        window = gather_windows(P, start, self.order, 1)  # (*B, M, k, d)
        outputs = [(w[..., r : r + 1, :] @ window).squeeze(-2) for r in range(derivatives + 1)]
        return outputs, ({"w": w, "window": window} if keep_state else None)

    def backward(self, tables, start, u, state, grads, need_u, need_knots):
        P = tables
        if not state:  # recompute what the forward would have kept (the autograd Function keeps nothing)
            _, state = self.forward(P, start, u, len(grads) - 1, True)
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
        batch = tuple(P.shape[:-2])
        g_knots = sum_to_batch(scatter_windows(g_window, start, P.shape[-2], 1), batch, 2)
        return [g_knots], grad_u

    def jacobians(self, tables, start, u, derivatives):
        P = tables
        w = basis.weights(u, self.order, derivatives, cumulative=False)  # (..., M, R+1, k)
        batch = torch.broadcast_shapes(tuple(P.shape[:-2]) + (1,), start.shape)[:-1]
        eye = torch.eye(self.dim, dtype=P.dtype, device=P.device)
        return [
            (w[..., r, :, None, None] * eye).expand(*batch, *w.shape[-3:-2], self.order, self.dim, self.dim)
            for r in range(derivatives + 1)
        ]

    def differentiable(self, knots, start, u, derivatives, method):
        """``"recursive"`` blends the k control points directly (eq. 17); ``"product"`` uses the
        cumulative form p_i + Σ_j λ_j(u) (p_{i+j} - p_{i+j-1}) (eq. 19), an algebraically
        independent route kept so every spline kind accepts both methods."""
        (P,) = knots
        cumulative = method == "product"
        w = basis.weights(u, self.order, derivatives, cumulative=cumulative)  # (..., M, R+1, k)
        window = gather_windows(P, start, self.order, 1)  # (*B, M, k, d)
        if cumulative:
            # Rows [p_i, d_1, …, d_{k-1}] with d_j = p_{i+j} - p_{i+j-1}.
            window = torch.cat((window[..., :1, :], window.diff(dim=-2)), dim=-2)
        return [(w[..., r : r + 1, :] @ window).squeeze(-2) for r in range(derivatives + 1)]


class RdSpline(KnotTensorSpline):
    """A batch of uniform B-splines of order k in R^d.

    p(u) = [p_i … p_{i+k-1}] M^(k) [1, u, …, u^{k-1}]ᵀ, identical to
    ``scipy.interpolate.BSpline`` on the knot vector t0 + dt·(arange(N + k) - (k - 1)) with degree
    k - 1. Derivatives are plain dp/dt, d²p/dt², d³p/dt³.

    Args:
        knots: (*B, N, d) control points, float32 or float64, N ≥ order. May carry an autograd graph.
        order: k ≥ 2. dt: knot spacing (> 0, seconds). t0: time of knot 0.
        trainable: add the parameter ``delta`` (*B, N, d), knots = base_knots + δ (default: unless
            the knots require grad).

    ``method="recursive"`` blends the k control points directly; ``method="product"`` uses the
    cumulative form (see :class:`RdKernel`).
    """

    def __init__(
        self,
        knots: Tensor,
        order: int = 4,
        dt: float = 1.0,
        t0: float = 0.0,
        trainable: bool | None = None,
        grid=None,
    ) -> None:
        knots = V.check_tensor(knots, "knots")
        if knots.ndim < 2:
            raise ValueError(f"knots must have shape (*B, N, d), got {tuple(knots.shape)}")
        super().__init__(rd_kind(knots.shape[-1]), knots, order, dt, t0, trainable, grid)
