"""Planar calibration targets and the camera pose from one image of one.

A :class:`CalibrationTarget` holds the 3-D corners of a checkerboard or an AprilGrid in the
target's own frame (the plane z = 0, x along the columns, y along the rows). :func:`target_pose`
finds the pose of the target in the camera, T_CT, from the pixels of its corners in one image:
the homography of the plane (Zhang, *A flexible new technique for camera calibration*, IEEE PAMI
2000) on the undistorted, normalized image points gives a first pose, and a few Gauss–Newton steps
on the reprojection error (through the camera model, distortion included) refine it. That is the
start of a camera–IMU fit far from the answer: no pose guess is needed.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import torch
from torch import Tensor

from .cameras import CameraModel, camera_model
from .lie import se3, so3


@dataclass(frozen=True)
class CalibrationTarget:
    """Corners (N, 3) of a planar target in its frame (z = 0), and how they are laid out."""

    points: Tensor
    layout: str
    rows: int
    cols: int

    @staticmethod
    def checkerboard(
        rows: int, cols: int, spacing: float, dtype: torch.dtype = torch.float64, *, col_spacing: float | None = None
    ) -> CalibrationTarget:
        """The rows × cols inner corners of a checkerboard with squares of ``spacing`` metres,
        row-major: corner (i, j) at (j·spacing, i·spacing, 0). ``col_spacing``: the distance [m]
        between columns where it differs from the one between rows (Kalibr's colSpacingMeters
        beside rowSpacingMeters), corner (i, j) then at (j·col_spacing, i·spacing, 0)."""
        col_spacing = spacing if col_spacing is None else col_spacing
        _check_grid(rows, cols, spacing, "checkerboard")
        if not col_spacing > 0:
            raise ValueError(f"a checkerboard's col_spacing must be positive, got {col_spacing}")
        i, j = torch.meshgrid(torch.arange(rows, dtype=dtype), torch.arange(cols, dtype=dtype), indexing="ij")
        points = torch.stack((j * col_spacing, i * spacing, torch.zeros_like(i)), -1).reshape(-1, 3)
        return CalibrationTarget(points, "checkerboard", rows, cols)

    @staticmethod
    def aprilgrid(
        rows: int, cols: int, tag_size: float, tag_spacing: float = 0.3, dtype: torch.dtype = torch.float64
    ) -> CalibrationTarget:
        """An AprilGrid with Kalibr's geometry: rows × cols tags of side ``tag_size`` metres, the gap
        between tags ``tag_spacing`` × tag_size. Four corners per tag, tag by tag row-major, each
        tag's corners counter-clockwise from its origin: (0, 0), (s, 0), (s, s), (0, s). (The
        positions are Kalibr's; its corner *numbering* runs row-major over the 2·rows × 2·cols
        corner grid instead, so map Kalibr's ids before pairing them with these points.)"""
        _check_grid(rows, cols, tag_size, "aprilgrid")
        if not tag_spacing >= 0:
            raise ValueError(f"tag_spacing must be ≥ 0, got {tag_spacing}")
        pitch = tag_size * (1 + tag_spacing)
        corners = torch.tensor([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]], dtype=dtype) * tag_size
        i, j = torch.meshgrid(torch.arange(rows, dtype=dtype), torch.arange(cols, dtype=dtype), indexing="ij")
        origins = torch.stack((j * pitch, i * pitch), -1).reshape(-1, 1, 2)
        xy = (origins + corners).reshape(-1, 2)
        return CalibrationTarget(torch.cat((xy, torch.zeros(len(xy), 1, dtype=dtype)), 1), "aprilgrid", rows, cols)

    def __len__(self) -> int:
        return len(self.points)

    def center(self) -> Tensor:
        """(3,) the middle of the target."""
        return 0.5 * (self.points.amin(0) + self.points.amax(0))


@dataclass(frozen=True)
class TargetObservations:
    """A camera's detections of one target, frame by frame.

    stamps_ns: (F,) int64 frame stamps (strictly increasing; the start of each frame's exposure or
    readout, on the camera's clock). pixels: (F, N, 2) float64 (u, v) of the target's N corners
    (:attr:`CalibrationTarget.points`, in that order), NaN where a corner was not detected.
    images: the image each frame came from (a file name, or a bag topic and index), if known.
    source: where the detections were read from (for messages).
    """

    target: CalibrationTarget
    stamps_ns: Tensor
    pixels: Tensor
    images: tuple[str, ...] | None = None
    source: str = ""

    def __post_init__(self):
        stamps = torch.as_tensor(self.stamps_ns)
        if stamps.dtype != torch.int64 or stamps.ndim != 1:
            raise ValueError(f"stamps_ns must be (F,) int64 nanoseconds, got {stamps.dtype} {tuple(stamps.shape)}")
        F, N = len(stamps), len(self.target)
        pixels = torch.as_tensor(self.pixels, dtype=torch.float64)
        if pixels.shape != (F, N, 2):
            raise ValueError(
                f"pixels must have shape (F, N, 2) = ({F}, {N}, 2) (frames, target corners), got {tuple(pixels.shape)}"
            )
        if F > 1 and not bool((stamps.diff() > 0).all()):
            i = int(torch.nonzero(stamps.diff() <= 0)[0])
            raise ValueError(
                f"{self.source or 'observations'}: frame stamps must increase, frame {i + 1} ({int(stamps[i + 1])} ns) follows {int(stamps[i])} ns"
            )
        if self.images is not None and len(self.images) != F:
            raise ValueError(f"images must name each of the {F} frames, got {len(self.images)}")
        object.__setattr__(self, "stamps_ns", stamps)
        object.__setattr__(self, "pixels", pixels)
        if self.images is not None:
            object.__setattr__(self, "images", tuple(self.images))

    def __len__(self) -> int:
        return len(self.stamps_ns)

    @property
    def seen(self) -> Tensor:
        """(F, N) bool: the corners detected in each frame."""
        return torch.isfinite(self.pixels).all(-1)

    @property
    def num_corners(self) -> int:
        """Detected corners over all frames."""
        return int(self.seen.sum())

    def times(self, origin_ns: int) -> Tensor:
        """(F,) float64 seconds of the frames since ``origin_ns`` (exact from the int64 stamps)."""
        from .times import seconds_since

        return seconds_since(self.stamps_ns, origin_ns)

    def select(self, keep: Tensor) -> TargetObservations:
        """The frames where ``keep`` (F,) bool (or the indices it lists)."""
        keep = torch.as_tensor(keep)
        index = torch.nonzero(keep).flatten() if keep.dtype == torch.bool else keep
        images = None if self.images is None else tuple(self.images[int(i)] for i in index)
        return replace(self, stamps_ns=self.stamps_ns[index], pixels=self.pixels[index], images=images)

    def with_at_least(self, corners: int) -> TargetObservations:
        """The frames with at least ``corners`` detected corners."""
        return self.select(self.seen.sum(-1) >= corners)

    def flat(self, origin_ns: int) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """The detected corners one per row: frame time (M,) s since ``origin_ns``, pixel (M, 2),
        the corner on the target (M, 3), and the frame index (M,)."""
        frame, corner = torch.nonzero(self.seen, as_tuple=True)
        return self.times(origin_ns)[frame], self.pixels[frame, corner], self.target.points[corner].to(torch.float64), frame


def _check_grid(rows, cols, size, what):
    if int(rows) != rows or int(cols) != cols or rows < 1 or cols < 1 or rows * cols < 2:
        raise ValueError(f"a {what} needs whole rows, cols ≥ 1 (and at least 2 corners), got {rows} × {cols}")
    if not size > 0:
        raise ValueError(f"a {what}'s size must be positive, got {size}")


def homography(source: Tensor, target: Tensor, valid: Tensor | None = None) -> Tensor:
    """The 3 × 3 homography H with target ∝ H [source; 1] from point pairs (..., N, 2), by the
    normalized direct linear transform (Hartley), H[2, 2] = 1; batched over the leading dimensions.

    ``valid`` (..., N) bool leaves pairs out (each problem needs at least 4). Raises ValueError
    when the pairs do not determine H (fewer than 4, collinear or repeated points)."""
    if source.shape != target.shape or source.dim() < 2 or source.shape[-1] != 2:
        raise ValueError(
            f"homography needs two (..., N, 2) point sets of one shape, got {tuple(source.shape)} and {tuple(target.shape)}"
        )
    w = torch.ones(source.shape[:-1], dtype=source.dtype) if valid is None else valid.to(source.dtype)
    if int(w.sum(-1).min()) < 4:
        raise ValueError(f"homography needs N ≥ 4 point pairs per problem, got {int(w.sum(-1).min())}")
    source, target = source.nan_to_num(0.0), target.nan_to_num(0.0)
    n = w.sum(-1, keepdim=True)  # (..., 1)

    def normalize(x):
        """Centred and scaled to a mean distance √2 from the origin (the pairs in w only)."""
        mean = (w.unsqueeze(-1) * x).sum(-2) / n
        spread = ((x - mean.unsqueeze(-2)).norm(dim=-1) * w).sum(-1, keepdim=True) / n
        scale = (2**0.5) / spread.clamp_min(1e-300)
        T = torch.zeros(*x.shape[:-2], 3, 3, dtype=x.dtype)
        T[..., 0, 0] = T[..., 1, 1] = scale[..., 0]
        T[..., :2, 2] = -scale * mean
        T[..., 2, 2] = 1.0
        return (x - mean.unsqueeze(-2)) * scale.unsqueeze(-1), T

    s, Ts = normalize(source)
    t, Tt = normalize(target)
    ones = torch.ones(*s.shape[:-1], 1, dtype=s.dtype)
    zeros = torch.zeros(*s.shape[:-1], 3, dtype=s.dtype)
    sh = torch.cat((s, ones), -1)
    mask = w.unsqueeze(-1)  # a left-out pair contributes zero rows: the null space is unchanged
    A = torch.cat((mask * torch.cat((sh, zeros, -t[..., :1] * sh), -1), mask * torch.cat((zeros, sh, -t[..., 1:] * sh), -1)), -2)
    # The null vector of A (2N × 9) from the 9 × 9 AᵀA (an SVD of A would also form 2N × 2N factors,
    # gigabytes for a thousand images). A unique homography needs rank 8: the second-smallest
    # eigenvalue (the 8th singular value squared) must not vanish — below 1e-12 of the largest
    # (σ₈/σ₁ < 1e-6) it is rounding, since eigh of AᵀA is accurate to ε·‖A‖² only.
    eigenvalues, eigenvectors = torch.linalg.eigh(A.transpose(-1, -2) @ A)
    degenerate = eigenvalues[..., 1] <= 1e-12 * eigenvalues[..., -1]
    if bool(degenerate.any()):
        which = torch.nonzero(degenerate.reshape(-1)).flatten().tolist()
        raise ValueError(f"the points do not determine a homography (collinear or repeated) in problems {which[:10]}")
    Hn = eigenvectors[..., :, 0].reshape(*A.shape[:-2], 3, 3)
    H = torch.linalg.solve(Tt, Hn @ Ts)
    return H / H[..., 2:, 2:]


@dataclass(frozen=True)
class TargetPose:
    """The target's pose in the camera T_CT (..., 4, 4), the RMS reprojection error [px] of its
    observed corners (...,), and the Gauss–Newton iterations run.

    ``rms`` is per coordinate: √(mean over the observed corners of Δu² and Δv²), i.e. the
    per-corner RMS of |Δ| divided by √2, so that it compares directly with a pixel noise σ per axis
    (as every other reprojection figure of the project: the camera–IMU fit's summary, the docs).
    """

    pose: Tensor
    rms: Tensor
    iterations: int


def target_pose(
    target: CalibrationTarget | Tensor,
    pixels: Tensor,
    intrinsics: Tensor,
    camera: str | CameraModel = "pinhole-radtan",
    iterations: int = 10,
) -> TargetPose:
    """T_CT from one image, batched over images: pixels (..., N, 2) of the target's corners (N, 3)
    (a :class:`CalibrationTarget` or its points); NaN pixels are corners not seen.

    The homography of the plane on the undistorted normalized points, decomposed into R, t (R made
    a rotation by SVD, the target in front of the camera), then up to ``iterations`` Gauss–Newton
    steps on the reprojection error (a step that does not lower an image's error is not taken).
    Raises ValueError for an image with fewer than 4 corners or a degenerate view, naming it.
    """
    points = target.points if isinstance(target, CalibrationTarget) else target
    model = camera_model(camera)
    points = points.to(torch.float64)
    if points.dim() != 2 or points.shape[-1] != 3 or pixels.shape[-2:] != (len(points), 2):
        raise ValueError(
            f"target_pose needs corners (N, 3) and pixels (..., N, 2), got {tuple(points.shape)} and {tuple(pixels.shape)}"
        )
    if float(points[:, 2].abs().max()) > 1e-9 * max(1.0, float(points.abs().max())):
        raise ValueError("target_pose needs a planar target with its corners at z = 0 in the target frame")
    batch = pixels.shape[:-2]
    pixels = pixels.to(torch.float64).reshape(-1, len(points), 2)
    intrinsics = intrinsics.to(torch.float64)
    valid = torch.isfinite(pixels).all(-1)  # (B, N)
    counts = valid.sum(-1)
    if bool((counts < 4).any()):
        few = torch.nonzero(counts < 4).flatten().tolist()
        raise ValueError(f"target_pose needs at least 4 observed corners per image, got {int(counts.min())} (images {few[:10]})")
    rays = model.unproject(torch.where(valid.unsqueeze(-1), pixels, intrinsics[2:4]), intrinsics)
    if bool(((rays[..., 2] <= 0) & valid).any()):
        raise ValueError("some corners unproject behind the camera: a homography needs a pinhole-like view")
    normalized = rays[..., :2] / rays[..., 2:]
    H = homography(points[:, :2].expand(len(pixels), -1, -1), normalized, valid)
    h1, h2, h3 = H[..., 0], H[..., 1], H[..., 2]
    # H ∝ [r1 r2 t]; homography() scaled it to H[2, 2] = 1 = t_z / λ, so a positive λ puts the
    # target in front of the camera (t_z > 0).
    scale = (2 / (h1.norm(dim=-1) + h2.norm(dim=-1))).unsqueeze(-1)
    r1, r2 = scale * h1, scale * h2
    U, _, Vh = torch.linalg.svd(torch.stack((r1, r2, torch.linalg.cross(r1, r2)), -1))
    S = torch.ones(len(U), 3, dtype=U.dtype)
    S[:, 2] = torch.linalg.det(U @ Vh)
    R = U @ torch.diag_embed(S) @ Vh
    t = scale * h3
    rms = _reprojection_rms(model, R, t, points, pixels, valid, intrinsics)
    done = 0
    while done < iterations:
        done += 1
        X_C = points @ R.transpose(-1, -2) + t.unsqueeze(-2)  # (B, N, 3)
        uv, J_point, _ = model.project(X_C, intrinsics, jacobians=True)
        mask = valid.unsqueeze(-1).to(uv.dtype)
        r = ((uv - pixels).nan_to_num(0.0) * mask).reshape(len(uv), -1)
        # Left steps: R ← Exp(ω) R, t ← t + δt: ∂X_C/∂ω = −(R X)^, ∂X_C/∂δt = I.
        J = torch.cat((J_point @ -so3.hat(points @ R.transpose(-1, -2)), J_point), -1) * mask.unsqueeze(-1)
        J = J.reshape(len(uv), -1, 6)
        step = torch.linalg.lstsq(J, -r.unsqueeze(-1)).solution.squeeze(-1)
        R_new, t_new = so3.exp(step[:, :3]) @ R, t + step[:, 3:]
        new_rms = _reprojection_rms(model, R_new, t_new, points, pixels, valid, intrinsics)
        better = new_rms <= rms  # NaN (a point pushed behind the camera) is not better
        converged = bool(((rms - new_rms).abs() <= 1e-12 * rms.clamp_min(1e-12)).all())
        R = torch.where(better[:, None, None], R_new, R)
        t = torch.where(better[:, None], t_new, t)
        rms = torch.where(better, new_rms, rms)
        if converged or not bool(better.any()):
            break
    pose = se3.from_rotation_translation(so3.project(R), t)
    return TargetPose(pose.reshape(*batch, 4, 4), rms.reshape(batch), done)


def _reprojection_rms(model, R, t, points, pixels, valid, intrinsics) -> Tensor:
    """(B,) √(mean over the observed corners and their two coordinates of (π(R X + t) − z)²) [px]:
    the RMS per coordinate, √(mean |π(R X + t) − z|² / 2)."""
    uv = model.project(points @ R.transpose(-1, -2) + t.unsqueeze(-2), intrinsics)
    # A NaN at an observed corner (pushed behind the camera) makes the image's error infinite.
    squared = torch.where(valid, (uv - pixels).square().sum(-1).nan_to_num(float("inf")), 0.0)
    # Two coordinates per corner: the mean over u and v, not over the corners' 2-D norms.
    return (squared.sum(-1) / (2 * valid.sum(-1))).sqrt()
