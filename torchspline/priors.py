"""Integrals of splines and motion priors: ∫ p dt, ∫ p⁽ʳ⁾ᵀ W p⁽ʳ⁾ dt and their use in the solver.

R^d splines (Furgale, "State Estimation for Robotics Using B-Splines", eq. 14–19 and 27–35): on
segment i with u = (t − t_i)/dt, p⁽ʳ⁾(t) = dt⁻ʳ Σ_j c_{i+j} Σ_n A_jn uⁿ with A = M D^r (the
blending matrix and its derivative, :func:`torchspline.basis.blending_matrix`). Hence

- the integral of the curve is the antiderivative F(t) = dt (Σ_{s<i} Σ_j c_{s+j} a_j(1) +
  Σ_j c_{i+j} a_j(u)), a_j(u) = Σ_n M_jn u^{n+1}/(n+1) (eq. 17–19), F(t_end) − F(t_start);
- the quadratic integral over [v₁, v₂] ⊂ [0, 1] of one segment is dt^{1−2r} Σ_{jj'} G_jj' c_{i+j}ᵀ W
  c_{i+j'} with G = A V Aᵀ, V_mn = (v₂^{m+n+1} − v₁^{m+n+1}) / (m+n+1) (eq. 33–35). As a quadratic
  form in the stacked knots it is block-banded: knots more than k − 1 apart never meet.

Both are exact, batched over the spline's *B and differentiable (plain torch ops).

Lie groups (SO(3), SE(3), SO(3)×R³) have no closed form: :func:`quadratic_integral` applies
Gauss–Legendre quadrature on each segment to the exact derivatives (the spline's velocity,
acceleration or jerk outputs, so ω, ω̇ and for SE(3)/SO(3)×R³ the translational parts too, W
picking the blocks). With n nodes per segment the rule is exact for polynomials of degree 2n − 1;
on R^d it is exact with n = k − r, and on Lie groups the integrand is smooth within a segment, so
the error falls fast with n (measured: see :data:`DEFAULT_LIE_NODES`).

:func:`motion_prior` turns the same quadrature into a residual block for
:func:`torchspline.estimation.solve`: residuals x(t_q) at the nodes with information w_q W, so
its cost is ½ ∫ xᵀ W x dt and its Gauss–Newton matrix is, on R^d, exactly
:func:`quadratic_integral_matrix`. :func:`bias_random_walk_prior` is the random-walk prior of a
bias spline (:mod:`torchspline.estimation.bias`), built on that matrix.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, TypeVar

import numpy as np
import torch
from torch import Tensor

from . import _validation as V
from . import basis
from .splines import RdSpline, UniformSpline, check_spline

if TYPE_CHECKING:
    from .estimation.bias import BiasSpline

_S = TypeVar("_S", bound=UniformSpline)

DEFAULT_LIE_NODES = 4
"""Extra Gauss–Legendre nodes per segment beyond k − r for Lie groups (default n = k − r + 4).

Measured worst relative error of :func:`quadratic_integral` with the default, against dense
Simpson quadrature of the product-rule derivatives, on random SO(3), SE(3) and SO(3)×R³ splines
with relative rotations of 0.6–2.5 rad per knot (tests/test_priors.py checks these bounds),
stated as

    r = 1 (velocity)      k = 3: 3e-7    k = 4: 3e-8    k = 5: 1e-9    k = 6: 3e-11
    r = 2 (acceleration)  k = 3: 1e-4    k = 4: 1e-5    k = 5: 4e-7    k = 6: 2e-8
    r = 3 (jerk)                         k = 4: 1e-3    k = 5: 5e-5    k = 6: 4e-6

(twice the worst of 54 splines per entry: 3 kinds × 3 step sizes × 6 seeds). Pass ``nodes=`` for more (the error falls geometrically with n: the integrand is smooth inside a
segment).
"""


def _check_spline(spline, what: str) -> UniformSpline:
    check_spline(spline, f"{what}: the spline")
    if spline.device.type == "meta":
        raise ValueError(f"{what}: the spline is on the meta device; it needs knots with data")
    return spline


def _interval_end(t, default: float, name: str) -> float:
    """An interval end as a float: None (the default), a number or a one-element tensor."""
    if t is None:
        return default
    V.reject_meta(t, name)
    if isinstance(t, Tensor) and t.numel() != 1:
        raise ValueError(f"{name} must be a scalar, got a tensor of shape {tuple(t.shape)}")
    try:
        return float(t)
    except (TypeError, ValueError) as e:
        raise type(e)(f"{name} must be a real number, got {t!r}") from None


def _check_interval(spline: UniformSpline, t_start, t_end) -> tuple[float, float]:
    a = _interval_end(t_start, spline.t0, "t_start")
    b = _interval_end(t_end, spline.t_max, "t_end")
    slack = spline.time_slack(spline.dtype)
    if not (np.isfinite(a) and np.isfinite(b)):
        raise ValueError(f"the interval [{a}, {b}] must be finite")
    if a > b:
        raise ValueError(f"t_start = {a} must not exceed t_end = {b}")
    if a < spline.t0 - slack or b > spline.t_max + slack:
        raise ValueError(
            f"the interval [{a:.6g}, {b:.6g}] s must lie in the spline's valid range [{spline.t0:.6g}, {spline.t_max:.6g}] s"
        )
    return max(a, spline.t0), min(b, spline.t_max)


def _check_weight(weight, dim: int, dtype: torch.dtype, device: torch.device) -> Tensor:
    """W as a (dim, dim) symmetric matrix: None (identity), a float, (dim,) diagonal or (dim, dim)."""
    if weight is None:
        return torch.eye(dim, dtype=dtype, device=device)
    V.reject_meta(weight, "weight")
    try:
        W = torch.as_tensor(weight, dtype=dtype, device=device)
    except (TypeError, ValueError, RuntimeError) as e:
        raise TypeError(f"weight must be None, a float, ({dim},) or ({dim}, {dim}), got {type(weight).__name__}: {e}") from None
    if W.ndim == 0:
        W = W * torch.eye(dim, dtype=dtype, device=device)
    elif W.shape == (dim,):
        W = torch.diag(W)
    elif W.shape != (dim, dim):
        raise ValueError(f"weight must be a float, ({dim},) or ({dim}, {dim}), got {tuple(W.shape)}")
    if not bool(torch.isfinite(W).all()):
        raise ValueError("weight contains non-finite values")
    if not torch.allclose(W, W.T):
        raise ValueError("weight must be symmetric")
    return W


def _check_order(order: int, spline: UniformSpline) -> int:
    # Derivatives of order ≥ k are zero (R^d) or not continuous inside a segment's closure (k = 2
    # Lie splines have piecewise-constant velocity), so r stops at k − 1 (and at the jerk).
    highest = spline.order - 1 if spline.kind.euclidean else min(3, spline.order - 1)
    lowest = 0 if spline.kind.euclidean else 1
    if isinstance(order, bool) or not isinstance(order, int) or not lowest <= order <= highest:
        kind = (
            "an R^d spline of order k needs 0 ≤ r ≤ k − 1"
            if lowest == 0
            else "a Lie-group spline needs 1 ≤ r ≤ min(3, k − 1) (velocity, acceleration, jerk)"
        )
        raise ValueError(f"derivative order r = {order!r} out of range: {kind} (k = {spline.order})")
    return order


def _rd_spline(spline: _S, what: str) -> _S:
    if not isinstance(spline, UniformSpline) or not spline.kind.euclidean:
        raise TypeError(f"{what} is defined for R^d splines (RdSpline, closed form), got {type(spline).__name__}")
    return spline


def _segment_windows(knots: Tensor, order: int) -> Tensor:
    """(*B, N, d) → (*B, S, d, k): the k knots of each of the S = N − k + 1 segments."""
    return knots.unfold(-2, order, 1)


# ---- the integral of the curve ------------------------------------------------------------------
def integral(spline: RdSpline, t_start=None, t_end=None) -> Tensor:
    """∫_{t_start}^{t_end} p(t) dt, exactly (Furgale eq. 14–19).

    Args:
        spline: an :class:`~torchspline.RdSpline` with knots (*B, N, d).
        t_start, t_end: None (t0 / t_max), floats, or tensors (M,) of interval ends (shared by the
            batch, like query times); t_start > t_end gives the negative integral.
    Returns:
        (*B, d) for scalar ends, (*B, M, d) for (M,) ends. Differentiable in the knots and the ends
        (d/dt_end = p(t_end)).
    """
    spline = _rd_spline(spline, "integral")
    _check_spline(spline, "integral")
    ends = []
    for t, default, name in ((t_start, spline.t0, "t_start"), (t_end, spline.t_max, "t_end")):
        V.reject_meta(t, name)
        if isinstance(t, (str, bytes, complex)):
            raise TypeError(f"{name} must be None, a real number or a tensor, got {type(t).__name__} {t!r}")
        try:
            t = torch.as_tensor(default if t is None else t, dtype=spline.dtype, device=spline.device)
        except (TypeError, ValueError, RuntimeError) as e:
            raise TypeError(f"{name} must be None, a real number or a tensor: {e}") from None
        if t.ndim > 1:
            raise ValueError(f"interval ends must be scalars or (M,) tensors, got shape {tuple(t.shape)}")
        ends.append(t)
    scalar = ends[0].ndim == 0 and ends[1].ndim == 0
    try:
        a, b = torch.broadcast_tensors(*(e.reshape(-1) for e in ends))
    except RuntimeError:
        raise ValueError(f"t_start {tuple(ends[0].shape)} and t_end {tuple(ends[1].shape)} do not broadcast") from None
    value = _antiderivative(spline, b) - _antiderivative(spline, a)
    return value[..., 0, :] if scalar else value


def _antiderivative(spline: RdSpline, t: Tensor) -> Tensor:
    """F(t) = ∫_{t0}^{t} p (*B, M, d) for times t (M,)."""
    k, dt = spline.order, spline.dt
    start, u = spline.locate(t)
    M = basis.blending_matrix(k, dtype=spline.dtype, device=spline.device)  # (k, k) [j, n]
    powers = torch.arange(1, k + 1, dtype=spline.dtype, device=spline.device)
    windows = _segment_windows(spline.knots, k)  # (*B, S, d, k)
    # a(1): each knot's share of a whole segment; prefix sums give the integral up to segment i.
    whole = windows @ (M @ (1.0 / powers))  # (*B, S, d)
    before = torch.cat([torch.zeros_like(whole[..., :1, :]), whole.cumsum(-2)], -2)  # (*B, S+1, d)
    a_u = (u.unsqueeze(-1) ** powers / powers) @ M.T  # (M, k): a_j(u)
    partial = torch.einsum("...mdk,mk->...md", windows[..., start, :, :], a_u)
    return dt * (before[..., start, :] + partial)


# ---- quadratic integrals ------------------------------------------------------------------------
@dataclass
class QuadraticForm:
    """∫ p⁽ʳ⁾ᵀ W p⁽ʳ⁾ dt = vec(C)ᵀ Q vec(C) for knots C (N, d), as the blocks of a block-banded Q.

    blocks: (S, k, k, d, d); ``blocks[s, j, l]`` is the (d, d) block coupling knots s + j and s + l
    (summed over the segments s that touch both). vec(C) is knot-major (index n·d + a). The
    Hessian of the integral is 2Q; as a prior with cost ½ ∫ …, the Gauss–Newton matrix is Q.
    """

    blocks: Tensor
    num_knots: int

    @property
    def dim(self) -> int:
        return self.blocks.shape[-1]

    def dense(self) -> Tensor:
        """Q as a dense (N·d, N·d) matrix (for tests and small problems)."""
        S, k, _, d, _ = self.blocks.shape
        Q = self.blocks.new_zeros(self.num_knots, d, self.num_knots, d)
        for j in range(k):  # loops over the order only
            for l in range(k):
                idx = torch.arange(S, device=self.blocks.device)
                Q[idx + j, :, idx + l, :] += self.blocks[:, j, l]
        return Q.reshape(self.num_knots * d, self.num_knots * d)

    def value(self, knots: Tensor) -> Tensor:
        """vec(C)ᵀ Q vec(C) for knots (*B, N, d) → (*B,) (equal to :func:`quadratic_integral`)."""
        k = self.blocks.shape[1]
        windows = _segment_windows(knots, k)  # (*B, S, d, k)
        return torch.einsum("...saj,sjlab,...sbl->...", windows, self.blocks, windows)


def _segment_overlaps(spline: UniformSpline, a: float, b: float) -> tuple[Tensor, Tensor]:
    """v₁, v₂ (S,): each segment's part of [a, b] in its normalized time (v₁ = v₂ outside)."""
    S = spline.num_knots - spline.order + 1
    starts = spline.t0 + spline.dt * torch.arange(S, dtype=torch.float64)
    v1 = ((a - starts) / spline.dt).clamp(0.0, 1.0)
    v2 = ((b - starts) / spline.dt).clamp(0.0, 1.0)
    return v1.to(spline.dtype).to(spline.device), v2.to(spline.dtype).to(spline.device)


def _segment_gram(spline: UniformSpline, order: int, a: float, b: float) -> Tensor:
    """G_s = dt^{1−2r} A V_s Aᵀ (S, k, k), A = M D^r, V_s the moment matrix of segment s's part."""
    k = spline.order
    A = basis.blending_matrix(k, derivative=order, dtype=spline.dtype, device=spline.device)
    v1, v2 = _segment_overlaps(spline, a, b)
    p = torch.arange(k, dtype=spline.dtype, device=spline.device)
    e = p[:, None] + p[None, :] + 1  # m + n + 1
    V = (v2[:, None, None] ** e - v1[:, None, None] ** e) / e  # (S, k, k)
    G = A @ V @ A.T
    return spline.dt ** (1 - 2 * order) * 0.5 * (G + G.transpose(-1, -2))  # symmetric up to rounding: make it exact


def quadratic_integral(
    spline: UniformSpline, order: int = 1, weight=None, t_start=None, t_end=None, nodes: int | None = None
) -> Tensor:
    """∫_{t_start}^{t_end} x(t)ᵀ W x(t) dt for x the r-th time derivative, per trajectory (*B,).

    Args:
        spline: any spline kind. R^d: exact closed form (Furgale eq. 27–35), r = 0 … k − 1.
            SO(3) / SE(3) / SO(3)×R³: x is the spline's velocity (r = 1), acceleration (2) or jerk
            (3) output — ω (SO3), [v, ω] body twist (SE3), [ṗ, ω] (SO3xR3) and their derivatives —
            integrated by Gauss–Legendre quadrature with ``nodes`` per segment (default k − r +
            :data:`DEFAULT_LIE_NODES`).
        order: r.
        weight: W: None (identity), a float, (D,) diagonal or (D, D), D = the size of x.
        t_start, t_end: a sub-interval of [t0, t_max] (default: all of it), floats.
        nodes: Gauss–Legendre nodes per segment (Lie groups only; R^d is always exact).
    Returns:
        (*B,), differentiable w.r.t. the knots.
    """
    _check_spline(spline, "quadratic_integral")
    order = _check_order(order, spline)
    a, b = _check_interval(spline, t_start, t_end)
    if spline.kind.euclidean:
        if nodes is not None:
            raise ValueError("nodes applies to Lie-group splines only; the R^d integral is exact")
        W = _check_weight(weight, spline.tangent_dim, spline.dtype, spline.device)
        G = _segment_gram(spline, order, a, b)  # (S, k, k)
        windows = _segment_windows(spline.knots, spline.order)  # (*B, S, d, k)
        return torch.einsum("...saj,sjl,ab,...sbl->...", windows, G, W, windows)
    times, w = quadrature_nodes(spline, a, b, _lie_nodes(spline, order, nodes))
    out = spline.evaluate(times, derivatives=order)
    x = (out.velocity, out.acceleration, out.jerk)[order - 1]  # (*B, M, D)
    assert x is not None  # evaluated with derivatives=order
    W = _check_weight(weight, x.shape[-1], spline.dtype, spline.device)
    return torch.einsum("...ma,ab,...mb,m->...", x, W, x, w)


def _lie_nodes(spline: UniformSpline, order: int, nodes: int | None) -> int:
    n = max(spline.order - order, 1) + DEFAULT_LIE_NODES if nodes is None else nodes
    if isinstance(n, bool) or not isinstance(n, int) or n < 1:
        raise ValueError(f"nodes must be a positive int, got {nodes!r}")
    return n


def quadratic_integral_matrix(spline: RdSpline, order: int = 1, weight=None, t_start=None, t_end=None) -> QuadraticForm:
    """The quadratic integral of :func:`quadratic_integral` as a block-banded form in the knots.

    Depends on the time grid, r, W and the interval only (not on the knot values). Returns a
    :class:`QuadraticForm` with blocks (S, k, k, d, d) = G_s ⊗ W, so that
    ``quadratic_integral(spline, …) == Q.value(spline.knots)``; ``Q.dense()`` is (N·d, N·d).
    """
    spline = _rd_spline(spline, "quadratic_integral_matrix")
    _check_spline(spline, "quadratic_integral_matrix")
    order = _check_order(order, spline)
    a, b = _check_interval(spline, t_start, t_end)
    W = _check_weight(weight, spline.tangent_dim, spline.dtype, spline.device)
    G = _segment_gram(spline, order, a, b)
    return QuadraticForm(G[:, :, :, None, None] * W, spline.num_knots)


# ---- quadrature and the solver prior ------------------------------------------------------------
def quadrature_nodes(spline: UniformSpline, t_start: float, t_end: float, nodes: int) -> tuple[Tensor, Tensor]:
    """Gauss–Legendre times and weights (M,) on every segment's part of [t_start, t_end].

    ``nodes`` per overlapped segment; Σ w f(t) integrates f over the interval, exactly for
    piecewise polynomials of degree ≤ 2·nodes − 1 (per segment).
    """
    xi, wi = np.polynomial.legendre.leggauss(nodes)
    v1, v2 = (v.double().cpu() for v in _segment_overlaps(spline, t_start, t_end))
    used = v2 > v1
    starts = spline.t0 + spline.dt * torch.arange(len(v1), dtype=torch.float64)[used]
    lo, hi = starts + spline.dt * v1[used], starts + spline.dt * v2[used]
    half, mid = (hi - lo) / 2, (hi + lo) / 2
    times = (mid[:, None] + half[:, None] * torch.from_numpy(xi)).reshape(-1)
    weights = (half[:, None] * torch.from_numpy(wi)).reshape(-1)
    return times.to(spline.dtype).to(spline.device), weights.to(spline.dtype).to(spline.device)


def motion_prior(
    spline: UniformSpline,
    order: int = 2,
    weight=None,
    t_start=None,
    t_end=None,
    nodes: int | None = None,
    name: str | None = None,
):
    """A residual block with cost ½ ∫ x⁽ʳ⁾ᵀ W x⁽ʳ⁾ dt, for :class:`torchspline.estimation.Problem`.

    r = 1 (velocity) or 2 (acceleration) on any kind, also r = 0 (position) on R^d: residuals
    x(t_q) − 0 at the Gauss–Legendre nodes with information w_q W. On R^d the default k − r nodes
    per segment make it exact: its Gauss–Newton matrix equals :func:`quadratic_integral_matrix`.
    On Lie groups it is the quadrature of :func:`quadratic_integral` (same default nodes).
    Scale W to set the prior's strength against the measurements.
    """
    from .estimation import residuals as R

    _check_spline(spline, "motion_prior")
    if (
        isinstance(order, bool)
        or not isinstance(order, int)
        or order not in (0, 1, 2)
        or (order == 0 and not spline.kind.euclidean)
    ):
        raise ValueError(f"motion_prior supports r = 1, 2 (and r = 0 on R^d), got {order!r}")
    a, b = _check_interval(spline, t_start, t_end)
    n = max(spline.order - order, 1) if spline.kind.euclidean and nodes is None else _lie_nodes(spline, order, nodes)
    times, w = quadrature_nodes(spline, a, b, n)
    D = spline.tangent_dim  # the size of the spline's derivative outputs (and of R^d values)
    W = _check_weight(weight, D, spline.dtype, spline.device)
    info = w[:, None, None] * W
    zeros = times.new_zeros(len(times), D)
    cls = (R.PositionResidual, R.VelocityResidual, R.AccelerationResidual)[order]
    return cls(times, zeros, information=info, name=name or f"motion prior (r = {order})")


# ---- the random-walk prior of a bias spline ------------------------------------------------------
def bias_random_walk_prior(name: str, bias_spline: BiasSpline, sigma, dim: int = 3, prior_name: str | None = None):
    """The random-walk prior ½ ∫_{t0}^{t_max} Σ_a ḃ_a(t)² / σ_a² dt on the bias knots ``name``.

    Args:
        name: the parameter holding the knots, shape (N·dim,) knot-major (as the IMU residual with
            ``bias_spline=bias_spline`` uses it).
        bias_spline: the :class:`~torchspline.estimation.bias.BiasSpline`.
        sigma: σ_rw, the random walk density — a float or (dim,) per axis, > 0: Kalibr's imu.yaml
            ``gyroscope_random_walk`` [rad/s²/√Hz] or ``accelerometer_random_walk`` [m/s³/√Hz]
            (units of the bias per √s). A larger σ lets the bias wander more.
        dim: the bias's size (3; 1 for a planar gyroscope).
        prior_name: a label for logs (default "<name> random walk").

    Returns:
        A :class:`~torchspline.estimation.MarginalPrior` on the parameter alone (no knots of the
        trajectory): r = J b with JᵀJ = H = Q ⊗ diag(σ⁻²), Q (N × N) the Gram matrix of ∫ ẇ_i ẇ_j dt
        (:func:`quadratic_integral_matrix`), so that ½ |r|² = ½ bᵀ H b is the
        integral above exactly. J has (N − 1)·dim rows: H's null space, the constant biases, is
        left out, so the prior does not pull the mean bias anywhere. It has the first-estimate
        semantics of a marginal prior, which for a quadratic prior are exact (J is constant).
    """
    from .estimation.bias import BiasSpline
    from .estimation.marginalization import MarginalPrior
    from .estimation.parameters import Euclidean

    if not isinstance(name, str):
        raise TypeError(f"name must be a parameter name, got {type(name).__name__}")
    if not isinstance(bias_spline, BiasSpline):
        raise TypeError(f"bias_spline must be a BiasSpline, got {type(bias_spline).__name__}")
    dim = V.check_int(dim, "dim", 1)
    try:
        s = torch.as_tensor(sigma, dtype=torch.float64).reshape(-1)
    except (TypeError, ValueError, RuntimeError) as e:
        raise TypeError(f"sigma must be a float or ({dim},) floats, got {type(sigma).__name__}: {e}") from None
    if s.numel() == 1:
        s = s.expand(dim)
    if s.shape != (dim,):
        raise ValueError(f"sigma must be a float or ({dim},) per axis, got {tuple(s.shape)}")
    if not bool((torch.isfinite(s) & (s > 0)).all()):
        raise ValueError(f"sigma (the random walk density) must be finite and > 0, got {s.tolist()}")
    N, k = bias_spline.num_knots, bias_spline.order
    grid = RdSpline(torch.zeros(N, 1, dtype=torch.float64), order=k, dt=bias_spline.dt, t0=bias_spline.t0, trainable=False)
    Q = quadratic_integral_matrix(grid, order=1).dense()  # (N, N): ∫ ẇ_i ẇ_j dt, the scalar Gram matrix
    # Q = U Λ Uᵀ: the N B-splines are independent on the range, so Q's only null direction is the
    # constant vector (Σ_j w_j ≡ 1, ḃ ≡ 0), with λ₀ ≈ 1e-16 λ_max against a next eigenvalue of
    # order λ_max / N² (a slow sine over the span): eigh's smallest eigenpair is that one. Dropping
    # it, and projecting the rounding of the others off the constant, makes J·1 = 0 to rounding
    # (1e-16 of |J|): the prior puts no information on the mean bias.
    lam, U = torch.linalg.eigh(0.5 * (Q + Q.T))
    root = lam[1:].clamp_min(0).sqrt()[:, None] * U[:, 1:].T  # (N − 1, N), rootᵀ root = Q on 1⊥
    root = root - root.mean(1, keepdim=True)
    J = torch.kron(root, torch.diag(1.0 / s))  # knot-major: column j·dim + a is knot j, axis a
    return MarginalPrior(
        first=0,
        knots=None,
        parameters={name: torch.zeros(N * dim, dtype=torch.float64)},
        spaces={name: Euclidean()},
        jacobian=J,
        residual=torch.zeros(J.shape[0], dtype=torch.float64),
        name=prior_name or f"{name} random walk",
    )
