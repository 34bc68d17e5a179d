"""Trajectory error metrics: absolute and relative pose errors (APE, RPE) with optional alignment.

The definitions are those of evo (M. Grupp, *evo: Python package for the evaluation of odometry
and SLAM*, 2017) and the TUM RGB-D benchmark (J. Sturm et al., IROS 2012), so the numbers here can
be set beside the ones people already report (the tests compare them with evo's own):

- APE of pose i: E_i = P_i⁻¹ Q_i (P estimate, Q reference, both T_world_body), after aligning P.
  ``translation``: ‖p_i − q_i‖; ``rotation_angle`` (rad) / ``rotation_angle_deg``: the angle of
  R(E_i); ``rotation_part``: ‖R(E_i) − I‖_F; ``full``: ‖E_i − I‖_F.
- RPE of a pair (i, j): E_ij = (Q_i⁻¹ Q_j)⁻¹ (P_i⁻¹ P_j), the same relations on E_ij, plus
  ``point_distance``: | ‖q_j − q_i‖ − ‖p_j − p_i‖ |. Pairs are every ``delta`` frames (i, i+δ),
  consecutive or all, or by travelled distance ``delta`` metres, chosen on the estimate.
- Alignment (Umeyama, *Least-squares estimation of transformation parameters between two point
  patterns*, IEEE PAMI 1991) of the estimate's positions onto the reference's: ``"se3"`` (rotation
  and translation), ``"sim3"`` (and scale: p ← s·p, then the rigid motion), ``"scale"`` (the scale
  alone), ``"origin"`` (the first poses made equal), ``None`` (none).
- Statistics of the errors: rmse, mean, median, std (population, ddof = 0), min, max, sse.

All on (M, 4, 4) float64 tensors, or on a spline evaluated at the reference times
(:func:`spline_ape`, :func:`spline_rpe`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor

from .lie import se3, so3

RELATIONS = ("translation", "rotation_angle", "rotation_angle_deg", "rotation_part", "full", "point_distance")
ALIGNMENTS = (None, "se3", "sim3", "scale", "origin")


@dataclass(frozen=True)
class ErrorStatistics:
    """The usual summary of a set of errors (in the relation's unit)."""

    rmse: float
    mean: float
    median: float
    std: float
    min: float
    max: float
    sse: float

    @staticmethod
    def of(errors: Tensor) -> ErrorStatistics:
        e = errors.detach().to(torch.float64)
        if e.numel() == 0:
            raise ValueError("no errors to summarize")
        squared = e.square()
        # The median of an even count is the mean of the middle two (as numpy's, not torch's lower one).
        s = e.sort().values
        n = len(s)
        median = float(s[n // 2]) if n % 2 else 0.5 * (float(s[n // 2 - 1]) + float(s[n // 2]))
        return ErrorStatistics(
            rmse=math.sqrt(float(squared.mean())),
            mean=float(e.mean()),
            median=median,
            std=float(e.std(correction=0)),
            min=float(e.min()),
            max=float(e.max()),
            sse=float(squared.sum()),
        )

    def as_dict(self) -> dict[str, float]:
        return dict(vars(self))


@dataclass(frozen=True)
class Alignment:
    """p ↦ s·R p + t applied to the estimate (rotation R (3, 3), translation t (3,), scale s)."""

    rotation: Tensor
    translation: Tensor
    scale: float = 1.0

    def apply(self, poses: Tensor) -> Tensor:
        """Poses (M, 4, 4) with their positions scaled by s, then moved by (R, t) (evo's order)."""
        R, p = poses[..., :3, :3], poses[..., :3, 3]
        return se3.from_rotation_translation(self.rotation @ R, (self.scale * p) @ self.rotation.T + self.translation)

    def matrix(self) -> Tensor:
        """(4, 4) Sim(3) matrix [[s R, t], [0, 1]]."""
        return se3.from_rotation_translation(self.scale * self.rotation, self.translation)


def umeyama(source: Tensor, target: Tensor, with_scale: bool = False) -> Alignment:
    """The similarity (or rigid motion) minimizing Σ ‖target_i − (s R source_i + t)‖², for point
    sets (M, 3). Raises ValueError when the points do not determine it (fewer than 3, or all on a
    line: the cross-covariance's second singular value below 1e-10 of the first)."""
    if source.shape != target.shape or source.dim() != 2 or source.shape[-1] != 3:
        raise ValueError(f"umeyama needs two (M, 3) point sets of one shape, got {tuple(source.shape)} and {tuple(target.shape)}")
    x, y = source.to(torch.float64), target.to(torch.float64)
    mx, my = x.mean(0), y.mean(0)
    xc, yc = x - mx, y - my
    variance = float(xc.square().sum()) / len(x)
    cov = yc.T @ xc / len(x)
    U, d, Vh = torch.linalg.svd(cov)
    # Rank < 2 (relative to the largest singular value): the rotation about the points' line is free.
    if not float(d[0]) > 0 or float(d[1]) <= 1e-10 * float(d[0]):
        raise ValueError("degenerate point sets (fewer than 3 points or all on a line): the alignment is not determined")
    S = torch.ones(3, dtype=x.dtype)
    if float(torch.linalg.det(U) * torch.linalg.det(Vh)) < 0:
        S[2] = -1.0  # a rotation, not a reflection
    R = U @ torch.diag(S) @ Vh
    s = float((d * S).sum()) / variance if with_scale else 1.0
    return Alignment(R, my - s * (R @ mx), s)


def _check_poses(poses: Tensor, name: str) -> Tensor:
    if poses.dim() != 3 or poses.shape[-2:] != (4, 4):
        raise ValueError(f"{name} must be poses (M, 4, 4), got {tuple(poses.shape)}")
    if not bool(torch.isfinite(poses).all()):
        raise ValueError(f"{name} has non-finite entries")
    return poses.detach().to(torch.float64)


def align(reference: Tensor, estimate: Tensor, how: str | None, first: int | None = None) -> tuple[Tensor, Alignment | None]:
    """The estimate (M, 4, 4) aligned onto the reference by ``how`` (:data:`ALIGNMENTS`), using
    its first ``first`` poses (None: all), and the alignment."""
    if how not in ALIGNMENTS:
        raise ValueError(f"alignment must be one of {ALIGNMENTS}, got {how!r}")
    if how is None:
        return estimate, None
    if how == "origin":
        T = reference[0] @ se3.inverse(estimate[0])
        a = Alignment(T[:3, :3], T[:3, 3])
        return a.apply(estimate), a
    n = slice(None) if first is None else slice(0, first)
    a = umeyama(estimate[n, :3, 3], reference[n, :3, 3], with_scale=how in ("sim3", "scale"))
    if how == "scale":
        a = Alignment(torch.eye(3, dtype=a.rotation.dtype), torch.zeros(3, dtype=a.rotation.dtype), a.scale)
    return a.apply(estimate), a


def rotation_angle(R: Tensor) -> Tensor:
    """(..., ) angle in [0, π] of rotations (..., 3, 3): atan2(‖axial(R)‖, (tr R − 1)/2), accurate
    to machine precision at every angle (arccos of the trace alone loses half the digits near 0)."""
    axial = so3.vee(R - R.transpose(-1, -2)) / 2
    cos = (R.diagonal(dim1=-2, dim2=-1).sum(-1) - 1) / 2
    return torch.atan2(axial.norm(dim=-1), cos)


def _relation_errors(E: Tensor, relation: str) -> Tensor:
    eye = torch.eye(4, dtype=E.dtype)
    if relation == "translation":
        return E[:, :3, 3].norm(dim=-1)
    if relation == "rotation_angle":
        return rotation_angle(E[:, :3, :3])
    if relation == "rotation_angle_deg":
        return torch.rad2deg(rotation_angle(E[:, :3, :3]))
    if relation == "rotation_part":
        return (E[:, :3, :3] - eye[:3, :3]).flatten(1).norm(dim=-1)
    if relation == "full":
        return (E - eye).flatten(1).norm(dim=-1)
    raise ValueError(f"relation must be one of {RELATIONS}, got {relation!r}")


@dataclass(frozen=True)
class PoseError:
    """Per-pose (APE) or per-pair (RPE) errors, their statistics and what produced them."""

    errors: Tensor
    statistics: ErrorStatistics
    relation: str
    alignment: Alignment | None = None
    pairs: Tensor | None = None  # (P, 2) index pairs of an RPE

    @property
    def rmse(self) -> float:
        return self.statistics.rmse


def _pair_poses(reference: Tensor, estimate: Tensor, what: str) -> tuple[Tensor, Tensor]:
    reference, estimate = _check_poses(reference, "reference"), _check_poses(estimate, "estimate")
    if len(reference) != len(estimate):
        raise ValueError(
            f"{what}: reference and estimate must have the same number of poses, got {len(reference)} and {len(estimate)}"
        )
    if len(reference) == 0:
        raise ValueError(f"{what}: no poses")
    return reference, estimate


def ape(
    reference: Tensor,
    estimate: Tensor,
    relation: str = "translation",
    alignment: str | None = None,
    align_first: int | None = None,
) -> PoseError:
    """Absolute pose error of ``estimate`` against ``reference``, both (M, 4, 4) T_world_body at
    the same M instants. ``alignment`` (:data:`ALIGNMENTS`) is applied to the estimate first."""
    reference, estimate = _pair_poses(reference, estimate, "ape")
    estimate, a = align(reference, estimate, alignment, align_first)
    if relation in ("translation", "point_distance"):
        errors = (estimate[:, :3, 3] - reference[:, :3, 3]).norm(dim=-1)
    else:
        errors = _relation_errors(se3.inverse(estimate) @ reference, relation)
    return PoseError(errors, ErrorStatistics.of(errors), relation, a)


def pairs_by_delta(poses: Tensor, delta: float, unit: str = "frames", all_pairs: bool = False, tolerance: float = 0.1) -> Tensor:
    """(P, 2) index pairs (i, j) of an RPE: ``unit="frames"``: j = i + δ (consecutive: i = 0, δ,
    2δ, ...; all pairs: every i); ``unit="meters"``: consecutive pairs each ≥ δ of travelled path
    apart, or (all pairs) for each i the j whose path distance is nearest δ, within δ·tolerance."""
    n = len(poses)
    if unit == "frames":
        if int(delta) != delta or delta < 1:
            raise ValueError(f"delta in frames must be a positive integer, got {delta}")
        d = int(delta)
        start = torch.arange(0, n - d) if all_pairs else torch.arange(0, n, d)[:-1] if n > d else torch.arange(0)
        pairs = torch.stack((start, start + d), 1) if len(start) else torch.zeros(0, 2, dtype=torch.long)
    elif unit == "meters":
        if delta <= 0:
            raise ValueError(f"delta in meters must be positive, got {delta}")
        steps = (poses[1:, :3, 3] - poses[:-1, :3, 3]).norm(dim=-1).tolist()
        if all_pairs:
            travelled = torch.cat((torch.zeros(1, dtype=poses.dtype), poses.new_tensor(steps).cumsum(0)))
            found = []
            for i in range(n - 1):
                ahead = travelled[i + 1 :] - travelled[i]
                k = int((ahead - delta).abs().argmin())
                if abs(float(ahead[k]) - delta) <= delta * tolerance:
                    found.append((i, i + 1 + k))
        else:
            ids, path = [0], 0.0
            for i, step in enumerate(steps, start=1):
                path += step
                if path >= delta:
                    ids.append(i)
                    path = 0.0
            found = list(zip(ids, ids[1:]))
        pairs = torch.tensor(found, dtype=torch.long).reshape(-1, 2)
    else:
        raise ValueError(f"delta unit must be 'frames' or 'meters', got {unit!r}")
    if len(pairs) == 0:
        raise ValueError(f"delta = {delta} {unit} gives no pose pairs among {n} poses: choose a smaller delta")
    return pairs


def rpe(
    reference: Tensor,
    estimate: Tensor,
    delta: float = 1,
    unit: str = "frames",
    relation: str = "translation",
    all_pairs: bool = False,
    alignment: str | None = None,
    tolerance: float = 0.1,
) -> PoseError:
    """Relative pose error over pairs :func:`pairs_by_delta` (chosen on the aligned estimate)."""
    reference, estimate = _pair_poses(reference, estimate, "rpe")
    estimate, a = align(reference, estimate, alignment)
    pairs = pairs_by_delta(estimate, delta, unit, all_pairs, tolerance)
    i, j = pairs[:, 0], pairs[:, 1]
    if relation == "point_distance":
        ref_d = (reference[j, :3, 3] - reference[i, :3, 3]).norm(dim=-1)
        est_d = (estimate[j, :3, 3] - estimate[i, :3, 3]).norm(dim=-1)
        errors = (ref_d - est_d).abs()
    else:
        Q = se3.inverse(reference[i]) @ reference[j]
        P = se3.inverse(estimate[i]) @ estimate[j]
        errors = _relation_errors(se3.inverse(Q) @ P, relation)
    return PoseError(errors, ErrorStatistics.of(errors), relation, a, pairs)


def spline_poses(spline, times: Tensor) -> Tensor:
    """(M, 4, 4) poses of a single SE(3) or SO(3)×R³ spline at ``times`` (M,)."""
    value = spline.evaluate(times.to(spline.dtype), derivatives=0).value
    if value.shape[-2:] != (4, 4) or value.dim() != 3:
        raise ValueError(
            f"spline_ape / spline_rpe need one SE(3) or SO(3)×R³ trajectory (poses (M, 4, 4)), got values {tuple(value.shape)}"
        )
    return value.detach()


def spline_ape(spline, times: Tensor, reference: Tensor, **kwargs) -> PoseError:
    """:func:`ape` of a spline evaluated at the reference's times (M,) against reference (M, 4, 4)."""
    return ape(reference, spline_poses(spline, times), **kwargs)


def spline_rpe(spline, times: Tensor, reference: Tensor, **kwargs) -> PoseError:
    """:func:`rpe` of a spline evaluated at the reference's times (M,) against reference (M, 4, 4)."""
    return rpe(reference, spline_poses(spline, times), **kwargs)
