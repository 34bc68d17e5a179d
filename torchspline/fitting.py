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
that cover the last sample; ``margin`` adds whole segments at both ends, so that the valid range
covers [first − margin, last + margin] (e.g. for a time offset a calibration will estimate), with
the knots there copies of the fitted end knots (the fit on the data is unchanged: its segments
keep their knots). :func:`grid_spanning` is the grid of whole segments over a given span with dt
adjusted to fit it (what a calibration builds its spline on). Knots whose basis functions see no sample are held only by the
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
from typing import Any

import numpy as np
import scipy.linalg
import torch
from torch import Tensor

from . import _validation as V
from . import basis, priors
from .splines import RdSpline, SplineKind, UniformSpline, kind_by_name, kind_names
from .splines.grid import MAX_GRID_KNOTS, grid_spanning  # noqa: F401 (ts.fitting.grid_spanning: the grid of a fit)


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

MAX_KNOTS = MAX_GRID_KNOTS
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


def _margins(margin) -> tuple[float, float]:
    """(before, after) seconds ≥ 0 from ``fit``'s margin: one number for both ends or a pair."""
    pair = tuple(margin) if isinstance(margin, (tuple, list)) else (margin, margin)
    if len(pair) != 2:
        raise ValueError(f"margin must be seconds ≥ 0 or a pair (before, after) of them, got {margin!r}")
    out = []
    for value in pair:
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or value < 0:
            raise ValueError(f"margin must be seconds ≥ 0 or a pair (before, after) of them, got {margin!r}")
        out.append(float(value))
    return out[0], out[1]


def _with_margin(spline: UniformSpline, kind: SplineKind, before: int, after: int) -> UniformSpline:
    """``spline`` with ``before`` copies of its first knot prepended and ``after`` copies of its
    last appended (t0 moved back by before·dt): the data's segments keep their knots."""
    if not (before or after):
        return spline
    knots = spline.knots.detach()  # (N, *value_shape)
    first, last = knots[:1], knots[-1:]
    parts = [first.expand(before, *first.shape[1:]), knots, last.expand(after, *last.shape[1:])]
    return kind.make_spline(
        torch.cat(parts), order=spline.order, dt=spline.dt, t0=spline.t0 - before * spline.dt, trainable=False
    )


def fit(
    times: Tensor,
    values: Tensor,
    kind: str | SplineKind,
    order: int = 4,
    dt: float = 0.1,
    *,
    t0: float | None = None,
    margin: float | tuple[float, float] = 0.0,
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
        t0: time of knot 0 of the data's grid (default: the first sample time; must not be later).
        margin: seconds ≥ 0 (or a pair (before, after)) the valid range must extend past the
            samples: ceil(margin / dt) whole segments are added at each end, so that [t0', t_max']
            ⊇ [first − margin, last + margin] (t0' = t0 − before-segments·dt). Their knots are
            copies of the fitted end knots — no sample sees them, so the fit cannot set them: the
            curve in the margin eases from the data's end towards the end knot, an initial guess
            for a solver with measurements there (a calibration's IMU under a time offset τ). The
            fit on the data is unchanged (same knots for the data's segments); ``rms`` is on the data.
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
    before, after = _margins(margin)
    dt, t0, num_knots = _grid(times, order, dt, t0)
    # Whole segments covering the margins (a hair of tolerance: a margin of exactly n·dt is n).
    extra = [max(0, math.ceil(m / dt - 1e-9)) for m in (before, after)]
    if num_knots + sum(extra) > MAX_KNOTS:
        raise ValueError(f"margin = {margin!r} s with dt = {dt:g} s needs more than {MAX_KNOTS:.0e} knots")
    if smoothness == 0:
        _check_support(times, w, order, dt, t0, num_knots)
    if kind.euclidean:
        spline = _fit_rd(times, values, w, order, dt, t0, num_knots, smoothness, smoothness_order)
        err = (spline.evaluate(times, 0).value - values).norm(dim=-1)
        result = FitResult(spline, _rms(err, w), seconds=_time.perf_counter() - started)
    else:
        result = _fit_lie(times, values, w, kind, order, dt, t0, num_knots, smoothness, smoothness_order, max_iterations, started)
    result.spline = _with_margin(result.spline, kind, *extra)
    return result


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

    dt: the suggestion (s). method: ``"spectrum"``, ``"validation"`` or ``"imu"``.
    spectrum: cutoff_hz (the frequency below which ``energy`` of the velocity spectrum lies).
    validation: candidates (s) and their held-out RMS errors (``errors``), in the fit's units.
    imu (:func:`suggest_imu_dt`): cutoff_hz of the sensor that sets dt (None when nothing moves),
    and ``sensors``: per sensor (``"gyroscope"``, ``"accelerometer"``) its ``cutoff_hz``,
    ``floor`` (noise power density, units²/Hz summed over the axes), ``signal_power`` and
    ``noise_power`` (units²), ``moving`` and the ``dt`` it alone would need.
    reason: one line saying how dt was chosen, for logs and summaries.
    """

    dt: float
    method: str
    cutoff_hz: float | None = None
    candidates: list[float] = field(default_factory=list)
    errors: list[float] = field(default_factory=list)
    reason: str = ""
    sensors: dict[str, dict] = field(default_factory=dict)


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
        dt = max(1.0 / (4.0 * cutoff), 2 * float(h.mean()))
        reason = f"velocity bandwidth {cutoff:.3g} Hz ({100 * energy:g}% of the power): dt = {dt:.4g} s"
        return DtSuggestion(dt, method, cutoff_hz=cutoff, reason=reason)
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
    reason = f"the largest of {len(candidates)} candidates with a held-out error within {100 * tolerance:g}% of the best: dt = {chosen:.4g} s"
    return DtSuggestion(chosen, method, candidates=candidates, errors=errors, reason=reason)


def _sample_rms(spline: UniformSpline, times: Tensor, values: Tensor, kind: SplineKind) -> float:
    """RMS of ‖e_m‖ for samples (the error of :func:`fit`'s cost)."""
    with torch.no_grad():
        e = kind.error(spline.evaluate(times, 0).value, values)
    return float(e.norm(dim=-1).square().mean().sqrt())


# ---- choosing dt from IMU samples -------------------------------------------------------------
IMU_DT_TOLERANCE = 0.006
"""The default ``tolerance`` of :func:`suggest_imu_dt` (calibrated on BROAD, see there)."""

IMU_MAX_DT = 0.1
"""The default ``max_dt`` of :func:`suggest_imu_dt` (s), also its answer for a still recording."""

_MIN_IMU_SAMPLES = 64


def spline_error_fraction(order: int, nu) -> np.ndarray:
    """The fraction of a sinusoid's power that the best (least-squares) spline of ``order`` with
    knot spacing dt misses, at ``nu`` = frequency · dt (cycles per knot interval; any shape).

    The shift-averaged error of the orthogonal projection onto the cardinal B-splines (Blu and
    Unser, *Quantitative Fourier Analysis of Approximation Techniques*, IEEE Trans. Signal
    Processing 1999): E(ω) = 1 − |φ̂(ω)|² / Σₙ |φ̂(ω + 2πn)|², with φ̂(ω) = sinc(ω / 2π)^order
    and ω = 2π·nu. It rises from 0 (slow motion) to about ½ at the knot grid's Nyquist rate
    (nu = ½), the steeper the higher the order; 40 aliases each side are exact to 1e-12.
    """
    nu = np.asarray(nu, dtype=np.float64)
    shifts = nu[..., None] + np.arange(-40, 41)
    power = np.sinc(shifts) ** (2 * order)
    return 1.0 - power[..., 40] / power.sum(-1)


def _nu_for(order: int, tolerance: float) -> float:
    """The largest nu ≤ ½ with spline_error_fraction(order, nu) ≤ tolerance (bisection: the
    fraction increases with nu on [0, ½])."""
    low, high = 0.0, 0.5
    if spline_error_fraction(order, high) <= tolerance:
        return high
    for _ in range(60):
        mid = 0.5 * (low + high)
        low, high = (mid, high) if spline_error_fraction(order, mid) <= tolerance else (low, mid)
    return low


def _uniform_runs(t: np.ndarray) -> tuple[float, list[tuple[int, int]]]:
    """The median sample spacing h and the gap-free runs of samples as index ranges [start, end);
    a gap is a spacing over 1.5 h (a dropout)."""
    h = np.diff(t)
    spacing = float(np.median(h))
    # Jitter is resampled away below; stamps where many intervals are much shorter than the
    # median are not one sampling rate (merged streams, bursts), and a spectrum would be meaningless.
    if float(np.mean(h < 0.75 * spacing)) > 0.05:
        raise ValueError(
            "times are too irregular for a spectrum: over 5% of the sample intervals are shorter than "
            f"3/4 of the median spacing {spacing:.4g} s (resample the IMU samples to one rate first)"
        )
    breaks = np.flatnonzero(h > 1.5 * spacing) + 1
    starts, ends = np.r_[0, breaks], np.r_[breaks, len(t)]
    return spacing, [(int(a), int(b)) for a, b in zip(starts, ends)]


def _welch_power(t: np.ndarray, x: np.ndarray, spacing: float, runs, segment: int) -> tuple[np.ndarray, int]:
    """(segment // 2 + 1,) the one-sided power spectral density of x (M, D), summed over the D
    axes (units²/Hz): Welch's average of Hann-windowed periodograms over half-overlapping
    segments of every gap-free run long enough, each run resampled linearly onto a uniform grid
    of the median spacing (so that mild stamp jitter does not matter); and the number of segments."""
    window = np.hanning(segment)
    scale = 2.0 * spacing / float(np.sum(window**2))  # one-sided density; DC and Nyquist doubled too (harmless here)
    total, count = np.zeros(segment // 2 + 1), 0
    for a, b in runs:
        n = int(np.floor((t[b - 1] - t[a]) / spacing + 1e-9)) + 1
        if n < segment:
            continue
        grid = t[a] + spacing * np.arange(n)
        y = np.stack([np.interp(grid, t[a:b], x[a:b, d]) for d in range(x.shape[1])], -1)
        for s0 in range(0, n - segment + 1, segment // 2):
            piece = y[s0 : s0 + segment]
            spectrum = np.fft.rfft((piece - piece.mean(0)) * window[:, None], axis=0)
            total += scale * (np.abs(spectrum) ** 2).sum(1)
            count += 1
    return total / count, count


def suggest_imu_dt(
    times: Tensor,
    gyro: Tensor,
    accel: Tensor | None = None,
    order: int = 5,
    *,
    energy: float = 0.99,
    tolerance: float = IMU_DT_TOLERANCE,
    min_dt: float | None = None,
    max_dt: float = IMU_MAX_DT,
) -> DtSuggestion:
    """Suggest the knot spacing of a spline fitted to IMU samples, from the motion's bandwidth.

    times (M,) s, increasing; gyro (M, 3) rad/s; accel (M, 3) m/s² or None. Returns a
    :class:`DtSuggestion` with method ``"imu"``: ``dt``, ``cutoff_hz`` of the sensor that sets it,
    a ``reason`` line and the per-sensor figures in ``sensors``.

    For each sensor:

    1. The power spectral density, summed over the axes: Welch's average of Hann-windowed
       periodograms of about 4 s (at least 64 samples, at most the longest gap-free run),
       half-overlapping. Gaps (spacings over 1.5 × the median, e.g. dropouts) split the samples
       into runs, each resampled onto a uniform grid of the median spacing; runs shorter than one
       segment are left out. Stamps where over 5% of the intervals are shorter than ¾ of the
       median are refused (ValueError).
    2. The noise floor: the median density over the top 40% of the band (f ≥ 0.6 × Nyquist),
       where a moving body has little power left; the noise power is floor × Nyquist.
    3. The power above the floor: P − floor in the bins 3 standard deviations of the noise above
       it (fewer averaged segments scatter more). A sensor whose above-floor power is below its
       noise power does not count as moving.
    4. The bandwidth f_c: the frequency below which ``energy`` (99%) of the above-floor power
       lies (linear between frequency bins) — or, for a sensor that barely moves, below which all
       but the noise power lies, when that is more (motion beyond f_c weaker than the noise adds
       no more to the residuals than the noise does).
    5. The spacing: the residuals compare the sensor with a derivative of the spline — the
       angular rate is (close to) an order k − 1 spline, the acceleration an order k − 2 one — so
       dt = nu / f_c, with nu the largest frequency · spacing at which that spline misses at most
       ``tolerance`` of a sinusoid's power (:func:`spline_error_fraction`).

    dt is the smallest of the moving sensors' spacings, clamped to [``min_dt``, ``max_dt``]
    (``min_dt`` default: 2 sample spacings, below which knots outnumber the samples that place
    them; ``max_dt`` default 0.1 s). When no sensor moves the answer is ``max_dt``, with a reason
    saying so.

    The tolerance (0.006: for k = 5 the accelerometer's nu is 0.30, i.e. dt = 1 / (3.3 f_c)) is
    calibrated on BROAD (285.7 Hz IMU, k = 5, the motion-capture + IMU fit of ``train.fit_imu``):
    the fast rotation trial 09 has an accelerometer bandwidth of 17–20 Hz over 60 s windows and
    needs dt ≤ 16.5 ms for an accelerometer residual RMS ≤ 0.5 m/s² (0.63 m/s² at 25 ms,
    0.51 at 17.5 ms, 0.42 at 12.5 ms on its hardest window); the slow translation trial 10
    (13–15 Hz) gets about 20 ms. A larger tolerance gives coarser knots (faster fits, stiffer
    splines); the bandwidth grows with ``energy``.
    """
    times, gyro = V.check_tensor(times, "times"), V.check_tensor(gyro, "gyro")
    if times.ndim != 1:
        raise ValueError(f"times must have shape (M,), got {tuple(times.shape)}")
    sensors = {"gyroscope": ("gyro", gyro)}
    if accel is not None:
        sensors["accelerometer"] = ("accel", V.check_tensor(accel, "accel"))
    for name, x in sensors.values():
        if x.ndim != 2 or x.shape[1] != 3 or x.shape[0] != times.shape[0]:
            raise ValueError(f"{name} must have shape (M, 3) with M = {times.shape[0]} (as times), got {tuple(x.shape)}")
        V.check_finite(x, name)
    V.check_finite(times, "times")
    order = V.check_order(order)
    if accel is not None and order < 3:
        raise ValueError(f"order must be ≥ 3 with accel (its accelerations are order k − 2 splines), got {order}")
    for value, name in ((energy, "energy"), (tolerance, "tolerance")):
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise TypeError(f"{name} must be a number in (0, 1), got {value!r}")
        if not 0 < value < 1:
            raise ValueError(f"{name} must be in (0, 1), got {value}")
    max_dt = V.check_positive_real(max_dt, "max_dt")
    if len(times) < _MIN_IMU_SAMPLES:
        raise ValueError(f"suggest_imu_dt needs at least {_MIN_IMU_SAMPLES} samples, got {len(times)}")
    t = times.detach().cpu().double().numpy()
    if not bool(np.all(np.diff(t) > 0)):
        raise ValueError("times must be strictly increasing")
    spacing, runs = _uniform_runs(t)
    longest = max(int(np.floor((t[b - 1] - t[a]) / spacing + 1e-9)) + 1 for a, b in runs)
    if longest < _MIN_IMU_SAMPLES:
        raise ValueError(
            f"suggest_imu_dt needs a run of at least {_MIN_IMU_SAMPLES} samples without gaps, the longest has {longest}"
        )
    min_dt = 2 * spacing if min_dt is None else V.check_positive_real(min_dt, "min_dt")
    if min_dt > max_dt:
        raise ValueError(f"min_dt ({min_dt:.4g} s) must not exceed max_dt ({max_dt:.4g} s)")
    # About 4 s per segment: 0.25 Hz resolution, fine against bandwidths of a few Hz and more; in
    # short recordings at most half the longest run, so that at least 3 segments are averaged.
    segment = int(min(max(longest // 2, _MIN_IMU_SAMPLES), max(_MIN_IMU_SAMPLES, 2 ** round(math.log2(4.0 / spacing)))))
    segment -= segment % 2
    freqs = np.fft.rfftfreq(segment, d=spacing)
    bin_width = float(freqs[1])
    nyquist = float(freqs[-1])
    report: dict[str, dict] = {}
    for sensor, (_, x) in sensors.items():
        power, count = _welch_power(t, x.detach().cpu().double().numpy(), spacing, runs, segment)
        floor = float(np.median(power[freqs >= 0.6 * nyquist]))
        # Noise alone scatters about the floor (a χ² of 2 degrees of freedom per axis and segment):
        # only bins 3 standard deviations above it count as motion, else a few-segment spectrum's
        # scatter spreads "signal" over the whole band and drags the bandwidth up.
        significant = power > floor * (1 + 3 * math.sqrt(1 / (3 * count)))
        above = np.where(significant, power - floor, 0.0)
        above[0] = 0.0  # the mean (a bias, gravity) is no motion
        signal, noise = float(above.sum() * bin_width), floor * nyquist
        entry: dict[str, Any] = {
            "floor": floor,
            "signal_power": signal,
            "noise_power": noise,
            "moving": signal > noise and signal > 0,
        }
        if entry["moving"]:
            # The motion left beyond f_c: (1 − energy) of it, or up to the noise power where that is
            # more (a barely moving sensor): what carries less power than the noise only adds to
            # the residuals what the noise does anyway, and following it would take knots for nothing.
            share = min(energy, 1.0 - noise / signal)
            entry["noise_limited"] = share < energy
            cumulative = np.cumsum(above) / above.sum()
            i = int(np.searchsorted(cumulative, share))
            below = cumulative[i - 1] if i > 0 else 0.0
            cutoff = float(freqs[i - 1] + (share - below) / (cumulative[i] - below) * bin_width) if i > 0 else bin_width
            cutoff = max(cutoff, bin_width)
            derivative = 1 if sensor == "gyroscope" else 2
            entry.update(cutoff_hz=cutoff, dt=_nu_for(order - derivative, tolerance) / cutoff)
        else:
            entry.update(cutoff_hz=None, dt=None)
        report[sensor] = entry
    moving = {name: e for name, e in report.items() if e["moving"]}
    if not moving:
        figures = ", ".join(f"{name} {e['signal_power']:.3g} vs {e['noise_power']:.3g}" for name, e in report.items())
        reason = f"no motion above the noise floor (power above it vs the noise power: {figures}): dt = max_dt = {max_dt:.4g} s"
        return DtSuggestion(max_dt, "imu", reason=reason, sensors=report)
    limiting = min(moving, key=lambda name: moving[name]["dt"])
    wanted = moving[limiting]["dt"]
    dt = min(max(wanted, min_dt), max_dt)
    bands = ", ".join(
        f"{name} {e['cutoff_hz']:.3g} Hz" + (" (all but the noise power above it)" if e["noise_limited"] else "")
        for name, e in moving.items()
    )
    still = [name for name in report if name not in moving]
    reason = (
        f"bandwidth {bands} ({100 * energy:g}% of the power above the noise floor"
        + (f"; {', '.join(still)} not moving" if still else "")
        + f"): dt = {dt:.4g} s from the {limiting} (order {order}, tolerance {tolerance:g})"
    )
    if dt != wanted:
        reason += f", clamped from {wanted:.4g} s to [{min_dt:.4g}, {max_dt:.4g}] s"
    return DtSuggestion(dt, "imu", cutoff_hz=moving[limiting]["cutoff_hz"], reason=reason, sensors=report)
