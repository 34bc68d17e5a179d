"""The numbers a calibration session reports, JSON-ready: residual statistics per block, the std,
misfit-aware std and correlations of the estimated parameters, and errors against a known truth.

Shared by the sessions (IMU + poses, camera + IMU); the figures are in :mod:`.plots`.
"""

from __future__ import annotations

import math

import torch

from .. import estimation as est


def finite_or_none(x: float) -> float | None:
    """JSON has no inf / NaN: undetermined values are written as null."""
    return x if math.isfinite(x) else None


ROBUST_LOSSES = ("none", "huber", "cauchy")


def robust_loss(name: str, scale: float = 3.0) -> est.RobustLoss | None:
    """The robust loss ``name`` ("none", "huber" or "cauchy") bending at the whitened residual norm
    ``scale``; None for "none" (least squares)."""
    if name not in ROBUST_LOSSES:
        raise ValueError(f"unknown robust loss {name!r}: one of {ROBUST_LOSSES}")
    if name == "none":
        return None
    if not (math.isfinite(scale) and scale > 0):
        raise ValueError(f"the robust loss's scale must be a positive number, got {scale!r}")
    return {"huber": est.HuberLoss, "cauchy": est.CauchyLoss}[name](scale)


def rms(x: torch.Tensor) -> float:
    """sqrt(mean ‖r‖²) over the rows of x (M, m)."""
    return float(x.pow(2).sum(-1).mean().sqrt())


def residual_table(problem: est.Problem) -> dict[str, torch.Tensor]:
    """Block name → its residuals (M, m) at the current estimate (unwhitened: in the block's units)."""
    return {res.name: problem.residual_values(res) for res in problem.residuals}


def residual_statistics(problem: est.Problem) -> dict[str, dict]:
    """Per block at the current estimate: rows used, rows skipped (non-finite), RMS of ‖r‖ and the
    RMS per component (the block's units), the largest ‖r‖, the block's cost ½Σρ(rᵀWr), and the
    whitened RMS per component √(mean rᵀWr / m) — 1 when the residuals scatter as the information
    the fit assumed says (above 1: the σ are too small for the data)."""
    costs = problem.residual_costs()
    stats = {}
    for res in problem.residuals:
        r = problem.residual_values(res)
        norm = r.norm(dim=-1)
        stats[res.name] = {
            "rows": int(r.shape[0]),
            "rows_skipped": res.num_dropped,
            "rms": rms(r),
            "rms_per_axis": r.pow(2).mean(0).sqrt().tolist(),
            "max": float(norm.max()) if len(norm) else None,
            "cost": costs[res.name],
            "whitened_rms": float((res.squared_norms(r).mean() / r.shape[1]).sqrt()) if len(r) else None,
        }
    return stats


@torch.no_grad()
def lever_arm_residuals(problem: est.Problem, block: str = "accelerometer") -> tuple[torch.Tensor, torch.Tensor]:
    """The accelerometer residual (M, 3) with the estimated lever arm, and with its terms removed
    (r = 0, everything else as fitted): what the centripetal and tangential terms explain."""
    accel = next(res for res in problem.residuals if res.name == block)
    params = problem.parameters
    with_arm = problem.residual_values(accel)
    without = problem.residual_values(accel, {**params, "lever_arm": torch.zeros_like(params["lever_arm"])})
    return with_arm, without


def variable_labels(problem: est.Problem) -> list[str]:
    """A label per extra variable in tangent order (e.g. "gravity[0]", "lever_arm[2]")."""
    labels = [""] * problem.num_extra
    for name, sl in problem.parameter_slices().items():
        for i in range(sl.stop - sl.start):
            labels[sl.start + i] = f"{name}[{i}]"
    return labels


def uncertainty_summary(problem: est.Problem, result: est.SolverResult, poorly_determined: dict[str, float]) -> dict:
    """std per parameter (tangent coordinates: vectors in their units, a gravity direction and a
    rotation in rad), the correlation matrix with its variable labels, the variance factor, and the
    parameters whose std exceeds their limit in ``poorly_determined`` (name → std) or that the data
    do not determine at all; std_misfit in the same layout, the misfit-aware std over time segments
    (est.misfit_uncertainty), with what it is."""
    u = result.uncertainty
    if u is None:
        unavailable = result.uncertainty_unavailable or "no free extra parameters"
        return {
            "std": {},
            "std_misfit": {},
            "std_misfit_about": unavailable,
            "correlation": None,
            "variance_factor": None,
            "poorly_determined": [],
            "uncertainty_unavailable": unavailable,
        }
    std = {name: [finite_or_none(float(v)) for v in sd] for name, sd in u.std.items()}
    poorly = []
    for name, sd in u.std.items():
        limit = poorly_determined.get(name)
        if name in u.unobservable() or (limit is not None and float(sd.max()) > limit):
            poorly.append(
                f"{name}: std {float(sd.max()):.3g} (above {limit:g})" if limit else f"{name}: not determined by the data"
            )
    correlation = [[finite_or_none(float(v)) for v in row] for row in u.correlation]
    std_misfit = {name: [finite_or_none(float(v)) for v in sd] for name, sd in u.misfit_std.items()}
    m = u.misfit
    if m is None or m.covariance is None:
        about = f"unavailable: {m.unavailable if m is not None else 'not computed'}"
    else:
        about = (
            f"sandwich over {m.segments} segments of {m.segment_seconds:.3g} s (knots eliminated, calibrated for what "
            "the fit absorbs): covers residuals correlated within a segment and model errors that vary between "
            "segments, not an error common to all of them; the formal std assume white noise"
        )
    return {
        "std": std,
        "std_misfit": std_misfit,
        "std_misfit_about": about,
        "correlation": {"variables": variable_labels(problem), "matrix": correlation},
        "variance_factor": u.variance_factor,
        "poorly_determined": poorly,
    }


def simulation_errors(problem: est.Problem, result: est.SolverResult, truth: dict[str, torch.Tensor]) -> dict:
    """Per free parameter: the error in its tangent coordinates (the step from the estimate to the
    truth) and z = error / std (|z| of a few at most when the reported std is right)."""
    errors, z = {}, {}
    std = result.std
    for name in problem.free:
        space, estimate = problem.spaces[name], problem.parameters[name]
        error = space.local(truth[name].to(estimate.dtype), estimate)
        errors[name] = error.tolist()
        if name in std:
            z[name] = [finite_or_none(float(e / s)) for e, s in zip(error, std[name])]
    return {"error": errors, "z": z}
