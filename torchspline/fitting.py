"""Fitting a spline to sampled values, and choosing the knot spacing.

    fit = ts.fitting.fit(times, values, "so3xr3", order=4, dt=0.05, smoothness=1e-4)
    fit.spline.evaluate(t, derivatives=2)      # resampled poses and their velocities, accelerations

:func:`fit` minimizes  Σ_m w_m ‖e_m‖²  +  λ ∫ x⁽ʳ⁾ᵀ x⁽ʳ⁾ dt  over the knots, with e_m the error of
sample m (R^d: p(t_m) − y_m; SO(3): Log(R(t_m) R̃_mᵀ); SE(3): Log(T T̃⁻¹); SO(3)×R³: [p − p̃,
Log(R R̃ᵀ)]) and the optional smoothness prior of :mod:`torchspline.priors` (λ = ``smoothness``,
r = ``smoothness_order``, over the whole valid range):

- R^d: linear least squares. The normal equations (AᵀWA + λQ) C = AᵀW Y are banded (bandwidth
  k − 1, one system shared by the d coordinates) and solved by ``scipy.linalg.solveh_banded``.
- the Lie-group kinds (SO(3), SE(3), SO(3)×R³, SE(2), SO(2)): Levenberg–Marquardt (:func:`torchspline.estimation.solve`) from knots set
  to the samples nearest their basis functions' centres, with the prior as a residual block
  (:func:`torchspline.priors.motion_prior`).

The grid: t0 = the first sample time (unless given), and the fewest whole segments of ``dt``
that cover the last sample. Knots whose basis functions see no sample are held only by the
smoothness prior: without one they are undetermined and :func:`fit` raises (use ``smoothness`` > 0
or a larger dt). Knots that see only a few samples near the ends of their support are determined
but poorly: their derivatives follow the samples' noise. For derivatives of measured poses, a small
prior helps much: on 5 s of BROAD motion capture (fine dt = 25 ms, k = 5) the angular velocity of
the fit differs from the independent gyroscope by 1.0 rad/s RMS without a prior and by 0.053 rad/s
with ``smoothness=1e-7`` (tests/test_fitting.py).

:func:`suggest_dt` proposes a spacing, from the samples' spectrum or by held-out error of trial
fits (see there for the trade-off).
"""

from __future__ import annotations

import math
import time as _time
from dataclasses import dataclass, field

import numpy as np
import scipy.linalg
import torch
from torch import Tensor

from . import _validation as V
from . import basis, priors
from .splines import RdSpline, SplineKind, UniformSpline, kind_by_name, kind_names


@dataclass
class FitResult:
    """The fitted spline and how well it matches the samples.

    rms: RMS of the sample errors ‖e_m‖ (R^d: the value's units; SO(3): rad; SE(3)/SO(3)×R³: the
    6-vector error, mixing m and rad — see ``rms_rotation`` / ``rms_position``).
    """

    spline: UniformSpline
    rms: float
    rms_rotation: float | None = None
    rms_position: float | None = None
    iterations: int = 0
    converged: bool = True
    seconds: float = 0.0


def _check_samples(times, values, kind: str | SplineKind) -> tuple[Tensor, Tensor, SplineKind]:
    if not isinstance(kind, (str, SplineKind)) or isinstance(kind, str) and kind not in kind_names():
        raise ValueError(f"kind must be one of {kind_names()} (or a SplineKind), got {kind!r}")
    times, values = V.check_tensor(times, "times"), V.check_tensor(values, "values")
    if times.ndim != 1:
        raise ValueError(f"times must have shape (M,), got {tuple(times.shape)}")
    if values.ndim < 2:
        raise ValueError(f"values must have shape (M, *value shape), got {tuple(values.shape)}")
    kind = kind_by_name(kind, values.shape[-1] if values.ndim == 2 else None)
    if tuple(values.shape[1:]) != kind.value_shape:
        raise ValueError(f"{kind.name} values must have shape {kind.describe_value()}, got {tuple(values.shape)}")
    if values.shape[0] != times.shape[0]:
        raise ValueError(f"{times.shape[0]} times but {values.shape[0]} values")
    if times.shape[0] == 0:
        raise ValueError("no samples: times and values have M = 0 rows (a fit needs M ≥ 1)")
    V.check_placement(values, "values", times.dtype, times.device, "times")
    V.check_finite(times, "times")
    V.check_finite(values, "values")
    kind.check_values(values, "values")
    return times, values, kind


MAX_KNOTS_PER_SAMPLE = 10
"""fit refuses grids with more than 10 knots per sample (+ k): almost all would be set by the prior alone."""

MAX_KNOTS = 10_000_000
"""An absolute cap on the knots of one fit (a grid that large is a wrong dt, not a fit)."""


def _grid(times: Tensor, order: int, dt: float, t0: float | None) -> tuple[float, float, int]:
    """(dt, t0, N): the fewest whole segments from t0 that cover every sample time."""
    V.reject_meta(dt, "dt")
    V.reject_meta(t0, "t0")
    dt, _ = V.check_time_parameters(dt, 0.0)
    first, last = float(times.min()), float(times.max())
    t0 = first if t0 is None else V.check_real(t0, "t0")
    if t0 > first:
        raise ValueError(f"t0 = {t0} is after the first sample time {first}")
    # Count in floating point first: (last − t0) / dt may be astronomically large (or inf).
    segments_f = (last - t0) / dt - 1e-9
    limit = min(MAX_KNOTS_PER_SAMPLE * len(times) + order, MAX_KNOTS)
    if not math.isfinite(segments_f) or segments_f + order - 1 > limit:
        raise ValueError(
            f"dt = {dt:g} s over the {last - t0:g} s of samples needs ~{segments_f + order - 1:.3g} knots, more than "
            f"{limit} (at most {MAX_KNOTS_PER_SAMPLE} per sample + k, and {MAX_KNOTS:.0e} in all); use a larger dt"
        )
    segments = max(1, math.ceil(segments_f))
    return dt, t0, segments + order - 1


def fit(
    times: Tensor,
    values: Tensor,
    kind: str | SplineKind,
    order: int = 4,
    dt: float = 0.1,
    *,
    t0: float | None = None,
    smoothness: float = 0.0,
    smoothness_order: int = 2,
    weights: Tensor | None = None,
    max_iterations: int = 30,
) -> FitResult:
    """Least-squares spline through samples (see the module docstring for the cost).

    Args:
        times: (M,) sample times (any order). values: (M, *value shape) of the kind: R^d (M, d);
            SO(3) (M, 3, 3); SE(3) and SO(3)×R³ (M, 4, 4); SE(2) (M, 3, 3); SO(2) (M, 2, 2).
        kind: a registered kind name (``"rd"``, ``"so3"``, ``"se3"``, ``"so3xr3"``, ``"se2"``,
            ``"so2"``) or a :class:`~torchspline.splines.SplineKind`. order: k. dt: knot spacing (s).
        t0: time of knot 0 (default: the first sample time; must not be later).
        smoothness: λ ≥ 0, the weight of ∫ x⁽ʳ⁾ᵀ x⁽ʳ⁾ dt. smoothness_order: r (R^d: 0 … k − 1;
            Lie groups: 1 or 2).
        weights: (M,) per-sample weights w_m ≥ 0 (default 1).
        max_iterations: for the Lie-group solve.
    Returns:
        :class:`FitResult` with a non-trainable spline of the samples' dtype.
    """
    started = _time.perf_counter()
    times, values, kind = _check_samples(times, values, kind)
    order = V.check_order(order)
    if not (isinstance(smoothness, (int, float)) and math.isfinite(smoothness) and smoothness >= 0):
        raise ValueError(f"smoothness must be a finite number ≥ 0, got {smoothness!r}")
    w = torch.ones_like(times) if weights is None else V.check_tensor(weights, "weights")
    if w.shape != times.shape or not bool((w >= 0).all()) or not bool(torch.isfinite(w).all()):
        raise ValueError(f"weights must be finite, ≥ 0 and of shape {tuple(times.shape)}")
    if not bool((w > 0).any()):
        raise ValueError("weights are all zero: no sample constrains the fit")
    dt, t0, num_knots = _grid(times, order, dt, t0)
    if smoothness == 0:
        _check_support(times, w, order, dt, t0, num_knots)
    if kind.euclidean:
        spline = _fit_rd(times, values, w, order, dt, t0, num_knots, smoothness, smoothness_order)
        err = (spline.evaluate(times, 0).value - values).norm(dim=-1)
        return FitResult(spline, _rms(err, w), seconds=_time.perf_counter() - started)
    return _fit_lie(times, values, w, kind, order, dt, t0, num_knots, smoothness, smoothness_order, max_iterations, started)


def _check_support(times: Tensor, w: Tensor, order: int, dt: float, t0: float, num_knots: int) -> None:
    """Without a prior, every knot needs a (weighted) sample under its basis function."""
    start = ((times.detach().double().cpu() - t0) / dt).floor().clamp(0, num_knots - order).long()
    seen = torch.zeros(num_knots, dtype=torch.float64)
    for j in range(order):
        seen.index_add_(0, start + j, w.detach().double().cpu())
    empty = (seen == 0).nonzero().flatten().tolist()
    if empty:
        raise ValueError(
            f"the fit is under-determined: knots {empty[:5]}{' …' if len(empty) > 5 else ''} of {num_knots} "
            f"(dt = {dt:g} s) see no samples (a gap in the data?); use smoothness > 0 or a larger dt"
        )


def _rms(errors: Tensor, w: Tensor) -> float:
    return float(((w * errors.square()).sum() / w.sum().clamp_min(1e-300)).sqrt())


def _fit_rd(times, values, w, order, dt, t0, num_knots, smoothness, smoothness_order) -> RdSpline:
    """Banded linear least squares, solved in float64 with scipy."""
    k = order
    grid = RdSpline(torch.zeros(num_knots, 1, dtype=torch.float64), order=k, dt=dt, t0=t0, trainable=False)
    t64 = times.detach().double().cpu()
    start, u = grid.locate(t64)
    b = basis.weights(u, k, 0, cumulative=False)[:, 0]  # (M, k): the blending weights of sample m
    w64, y = w.detach().double().cpu(), values.detach().double().cpu()
    # Lower band storage: band[o, n] = H[n + o, n].
    band = torch.zeros(k, num_knots, dtype=torch.float64)
    rhs = torch.zeros(num_knots, y.shape[1], dtype=torch.float64)
    for j in range(k):  # loops over the order only
        rhs.index_add_(0, start + j, (w64 * b[:, j])[:, None] * y)
        for l in range(j, k):
            band[l - j].index_add_(0, start + j, w64 * b[:, j] * b[:, l])
    if smoothness > 0:
        G = priors.quadratic_integral_matrix(grid, smoothness_order).blocks[..., 0, 0]  # (S, k, k)
        segments = torch.arange(G.shape[0])
        for j in range(k):
            for l in range(j, k):
                band[l - j].index_add_(0, segments + j, smoothness * G[:, j, l])
    try:
        knots = scipy.linalg.solveh_banded(band.numpy(), rhs.numpy(), lower=True)
    except np.linalg.LinAlgError:
        raise ValueError(
            f"the fit is under-determined: some of the {num_knots} knots (dt = {dt:g} s) see too few samples; "
            "use smoothness > 0 or a larger dt"
        ) from None
    return RdSpline(torch.from_numpy(knots).to(values), order=k, dt=dt, t0=t0, trainable=False)


def _knot_centres(order: int, dt: float, t0: float, num_knots: int) -> Tensor:
    """The time at the centre of each knot's basis function, t0 + dt (n + 1 − k/2)."""
    return t0 + dt * (torch.arange(num_knots, dtype=torch.float64) + 1 - order / 2)


def _fit_lie(times, values, w, kind, order, dt, t0, num_knots, smoothness, smoothness_order, max_iterations, started):
    from . import estimation as est

    if smoothness > 0 and smoothness_order not in (1, 2):
        raise ValueError(f"smoothness_order must be 1 or 2 for {kind.name} splines, got {smoothness_order!r}")
    # Initial knots: the sample nearest each knot's basis-function centre.
    order_idx = torch.argsort(times)
    t_sorted = times[order_idx].detach().double().cpu()
    centres = _knot_centres(order, dt, t0, num_knots).clamp(float(t_sorted[0]), float(t_sorted[-1]))
    right = torch.searchsorted(t_sorted, centres).clamp(1, len(t_sorted) - 1)
    left_closer = (centres - t_sorted[right - 1]) <= (t_sorted[right] - centres)
    nearest = order_idx[torch.where(left_closer, right - 1, right)].to(values.device)
    spline = kind.make_spline(kind.project(values[nearest]), order=order, dt=dt, t0=t0, trainable=False)
    m = spline.tangent_dim
    information = w[:, None, None] * torch.eye(m, dtype=values.dtype, device=values.device)
    blocks = [est.PoseResidual(times, values, information=information, name="samples")]
    if smoothness > 0:
        blocks.append(priors.motion_prior(spline, smoothness_order, smoothness, name="smoothness"))
    result = est.solve(est.Problem(spline, blocks), max_iterations=max_iterations)
    with torch.no_grad():
        e = blocks[0].residuals(spline, {})
    rot = e[:, kind.rotation_slice] if kind.rotation_slice is not None else None
    pos = e[:, kind.position_slice] if kind.position_slice is not None else None
    return FitResult(
        spline,
        _rms(e.norm(dim=-1), w),
        None if rot is None else _rms(rot.norm(dim=-1), w),
        None if pos is None else _rms(pos.norm(dim=-1), w),
        result.num_iterations,
        result.converged,
        _time.perf_counter() - started,
    )


# ---- choosing dt ------------------------------------------------------------------------------
@dataclass
class DtSuggestion:
    """A suggested knot spacing and the evidence for it.

    dt: the suggestion (s). method: ``"spectrum"`` or ``"validation"``.
    spectrum: cutoff_hz (the frequency below which ``energy`` of the velocity spectrum lies).
    validation: candidates (s) and their held-out RMS errors (``errors``), in the fit's units.
    """

    dt: float
    method: str
    cutoff_hz: float | None = None
    candidates: list[float] = field(default_factory=list)
    errors: list[float] = field(default_factory=list)


def _velocity_signal(times: Tensor, values: Tensor, kind: SplineKind) -> tuple[Tensor, Tensor]:
    """Finite-difference velocities between consecutive samples (M−1, D) and their mid times."""
    order_idx = torch.argsort(times)
    t, x = times[order_idx].double(), values[order_idx].double()
    h = t.diff()
    if bool((h <= 0).any()):
        raise ValueError("sample times must be distinct")
    return kind.finite_velocity(x[:-1], x[1:], h), (t[1:] + t[:-1]) / 2


def suggest_dt(
    times: Tensor,
    values: Tensor,
    kind: str | SplineKind,
    order: int = 4,
    *,
    method: str = "validation",
    energy: float = 0.99,
    candidates=None,
    tolerance: float = 0.05,
    smoothness: float = 0.0,
) -> DtSuggestion:
    """Suggest a knot spacing for :func:`fit`.

    The trade-off: a smaller dt follows faster motion but has more unknowns (slower solves) and,
    with noisy samples, starts to fit the noise; a larger dt smooths the noise and the motion
    alike. Two heuristics:

    - ``"spectrum"``: the frequency f_c below which ``energy`` (default 99%) of the power of the
      finite-difference velocity lies (angular and, for poses, linear), and dt = 1 / (4 f_c): two
      knots per half period of the fastest significant component, enough for a cubic spline to
      follow it to a few percent. Needs near-uniform sampling; white noise adds power at high
      frequencies and so lowers the suggestion, down to the floor of 2 sample spacings
      (pre-filter noisy data or use ``"validation"``).
    - ``"validation"`` (default): fit every ``candidates`` dt (default: a geometric grid from 2
      sample spacings to a tenth of the span) on 3 of every 4 samples and measure the RMS error
      on the held-out quarter; suggest the largest dt whose held-out error is within
      ``tolerance`` (5%) of the best (plus 10⁻⁶ of the worst, so that exact fits at rounding level
      count as equal). Slower (one fit per candidate), robust to noise.
    """
    times, values, kind = _check_samples(times, values, kind)
    if len(times) < 8:
        raise ValueError(f"suggest_dt needs at least 8 samples, got {len(times)}")
    if method == "spectrum":
        v, mid = _velocity_signal(times, values, kind)
        h = mid.diff()
        if float(h.std() / h.mean()) > 0.1:
            raise ValueError("the spectrum method needs near-uniform sampling (spacing varies > 10%); use method='validation'")
        if isinstance(energy, bool) or not isinstance(energy, (int, float)):
            raise TypeError(f"energy must be a number in (0, 1), got {energy!r}")
        if not 0 < energy < 1:
            raise ValueError(f"energy must be in (0, 1), got {energy}")
        power = np.abs(np.fft.rfft((v - v.mean(0)).numpy(), axis=0)) ** 2  # (F, D)
        freqs = np.fft.rfftfreq(v.shape[0], d=float(h.mean()))
        cumulative = np.cumsum(power.sum(1))
        if cumulative[-1] <= 0:
            raise ValueError("the samples do not move: no spectrum to choose dt from")
        cutoff = float(freqs[np.searchsorted(cumulative, energy * cumulative[-1])])
        cutoff = max(cutoff, float(freqs[1]))
        # Never finer than 2 sample spacings: below that the fit is under-determined anyway.
        return DtSuggestion(max(1.0 / (4.0 * cutoff), 2 * float(h.mean())), method, cutoff_hz=cutoff)
    if method != "validation":
        raise ValueError(f"method must be 'spectrum' or 'validation', got {method!r}")
    # Validate up front: the loop below reads a ValueError from fit as "under-determined at this dt".
    tolerance = V.check_positive_real(tolerance, "tolerance", allow_zero=True)
    V.check_order(order)
    if isinstance(smoothness, bool) or not (
        isinstance(smoothness, (int, float)) and math.isfinite(smoothness) and smoothness >= 0
    ):
        raise ValueError(f"smoothness must be a finite number ≥ 0, got {smoothness!r}")
    order_idx = torch.argsort(times)
    times, values = times[order_idx], values[order_idx]
    span = float(times[-1] - times[0])
    if not span > 0:
        raise ValueError("the sample times span zero seconds (all equal): no dt to choose")
    if candidates is None:
        spacing = float(times.diff().median())
        candidates = np.geomspace(2 * spacing, span / 10, 12).tolist()
    if isinstance(candidates, Tensor):
        V.reject_meta(candidates, "candidates")
        candidates = candidates.detach().cpu().reshape(-1).tolist()
    try:
        candidates = sorted(V.check_positive_real(c, "every candidate dt") for c in candidates)
    except TypeError:
        raise TypeError(f"candidates must be an iterable of positive numbers, got {candidates!r}") from None
    held_out = torch.zeros(len(times), dtype=torch.bool)
    held_out[1:-1:4] = True  # the ends stay in the fit so every candidate covers the held-out times
    errors = []
    for dt in candidates:
        try:
            result = fit(times[~held_out], values[~held_out], kind, order, dt, t0=float(times[0]), smoothness=smoothness)
        except ValueError:  # under-determined at this dt
            errors.append(math.inf)
            continue
        errors.append(_sample_rms(result.spline, times[held_out], values[held_out], kind))
    finite = [e for e in errors if math.isfinite(e)]
    if not finite:
        raise ValueError("no candidate dt gave a determined fit; pass larger candidates or smoothness > 0")
    # Within tolerance of the best; the small absolute term keeps exact fits (errors at rounding
    # level, where relative differences are noise) from preferring the finest grid.
    threshold = (1 + tolerance) * min(finite) + 1e-6 * max(finite)
    chosen = max(dt for dt, e in zip(candidates, errors) if e <= threshold)
    return DtSuggestion(chosen, method, candidates=candidates, errors=errors)


def _sample_rms(spline: UniformSpline, times: Tensor, values: Tensor, kind: SplineKind) -> float:
    """RMS of ‖e_m‖ for samples (the error of :func:`fit`'s cost)."""
    with torch.no_grad():
        e = kind.error(spline.evaluate(times, 0).value, values)
    return float(e.norm(dim=-1).square().mean().sqrt())
