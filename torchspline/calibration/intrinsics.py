"""Camera intrinsics from images of a planar calibration target (a camera-only calibration).

:func:`calibrate_intrinsics` estimates a camera's 8 intrinsics (fx, fy, cx, cy and four distortion
coefficients of a :mod:`torchspline.cameras` model) from a :class:`~torchspline.targets.TargetObservations`:

1. a first guess (:func:`initial_intrinsics`): Zhang's closed form from the homographies of the
   frames (*A flexible new technique for camera calibration*, IEEE PAMI 2000), distortion 0;
2. each frame's target pose T_CT from its corners with that guess
   (:func:`torchspline.targets.target_pose`: a homography, then Gauss–Newton);
3. Levenberg–Marquardt on the reprojection error r = π(T_CT X; θ) − z [px] of every detected
   corner, over the intrinsics θ (8,) and all the frames' poses together.

The poses are the *static pose block* of a camera-only calibration: one free rigid pose per frame,
6 parameters each, no trajectory tying them together. A step perturbs them on the left,
T_CT ← Exp(δ) T_CT with δ = [v, ω] (translation first, :mod:`torchspline.lie.se3`'s order), so
∂(T_CT X)/∂δ = [I, −(T_CT X)^]. The normal matrix is then block-arrow shaped: a 6 × 6 block U_f
per frame, its 6 × 8 coupling W_f to the intrinsics, and the 8 × 8 block V of the intrinsics. The
pose blocks are eliminated by the Schur complement (batched over the frames, float64),

    S = V − Σ_f W_fᵀ U_f⁻¹ W_f,   S δθ = −g_θ + Σ_f W_fᵀ U_f⁻¹ g_f,   δ_f = −U_f⁻¹ (g_f + W_f δθ),

so a step costs one 8 × 8 solve and F batched 6 × 6 solves, however many frames there are
(:func:`reprojection_step` is that step on its own). S at the estimate, undamped, is the
information of the intrinsics with the poses marginalized: the formal covariance of
:class:`IntrinsicsResult` is σ̂² S⁻¹.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TypeVar

import torch
from torch import Tensor

from ..cameras import INTRINSICS, CameraModel, Equidistant, camera_model
from ..lie import se3, so3
from ..progress import progress as _progress
from ..targets import TargetObservations, homography, target_pose
from .sensors import Camera

_R = TypeVar("_R")

F64 = torch.float64
MIN_FRAMES = 3  # Zhang's closed form needs 3 views (2 with zero skew); so does a well-posed fit
POSE_DOF = 6
# The central disc (radius as a fraction of the half diagonal, around the image centre) whose
# corners the first guess uses: there the lens distortion biases the homographies least. Widened
# step by step when too few frames have enough corners in it.
CENTRAL_FRACTIONS = (0.25, 0.35, 0.5, 0.75, 1.0, math.inf)
# How far the closed-form principal point may lie from the image centre (fraction of the width,
# height) before the first guess falls back to the centre: further out is an ill-conditioned
# solution (nearly fronto-parallel views), not a real lens.
PRINCIPAL_POINT_BAND = 0.25
# Below this ratio of the second-smallest to the largest eigenvalue of the conic's constraints the
# closed form counts as ill-conditioned. Measured on simulated views with 0.3 px noise: tilts of
# ±30° or more give 1e-2 to 1e-1 (and f within 1 %), tilts of ±1–8° give 2e-6 to 2e-4 (and f
# off by 3 % to a factor 6); EuRoC's cam1 recording gives 9e-3.
NULL_SPACE_GAP = 1e-3


@dataclass(frozen=True)
class IntrinsicsResult:
    """What :func:`calibrate_intrinsics` found.

    intrinsics: (8,) the estimate, in the model's order (fx, fy, cx, cy [px], then the distortion).
    std: (8,) formal standard deviations: √diag(σ̂² S⁻¹), S the Schur-reduced normal matrix of the
    intrinsics at the estimate (the frames' poses marginalized; the robust weights included), and
    σ̂² = Σ w r² / (2M − p) the residual variance per coordinate [px²] over the M corners with
    p = 8 + 6F' parameters (w = 1 without a robust loss: σ̂² = Σ r² / (2M − p)). They assume
    independent pixel noise and an exact model; systematic errors are not in them.
    correlation: (8, 8) the correlation matrix of that covariance (``covariance``).
    poses: (F', 4, 4) T_CT (target → camera) of the frames used, ``frames`` (F',) their indices in
    the observations.
    residuals: (M, 2) π(T_CT X; θ) − z [px] of the corners used, ``residual_frames`` (M,) their
    frame's index in the observations, ``residual_corners`` (M,) the corner's index on the target,
    ``pixels`` (M, 2) the detections.
    reprojection_rms_px: √(mean of the u² and v² residuals), per coordinate (a corner's error
    vector has two of them; per corner it is √2 larger).
    skipped: frames left out, by reason: ``"too_few_corners"`` (fewer than ``min_corners``) and
    ``"pose_failed"`` (:func:`~torchspline.targets.target_pose` refused the view) → frame indices.
    """

    intrinsics: Tensor
    std: Tensor
    correlation: Tensor
    covariance: Tensor
    poses: Tensor
    frames: Tensor
    residuals: Tensor
    residual_frames: Tensor
    residual_corners: Tensor
    pixels: Tensor
    reprojection_rms_px: float
    sigma2: float
    iterations: int
    termination: str
    converged: bool
    skipped: dict[str, tuple[int, ...]]
    model: str
    resolution: tuple[int, int]
    initial: Tensor
    initial_rms_px: float
    observations: TargetObservations | None = field(default=None, repr=False, compare=False)

    @property
    def frames_used(self) -> int:
        return len(self.frames)

    @property
    def frames_skipped(self) -> int:
        return sum(len(v) for v in self.skipped.values())

    def frame_rms(self) -> Tensor:
        """(F',) the RMS per coordinate [px] of each used frame's residuals (``frames`` order)."""
        local = torch.searchsorted(self.frames, self.residual_frames)
        sq = torch.zeros(len(self.frames), dtype=F64).index_add_(0, local, self.residuals.square().sum(-1))
        count = torch.zeros(len(self.frames), dtype=F64).index_add_(0, local, torch.ones(len(local), dtype=F64))
        return (sq / (2 * count)).sqrt()

    def camera(self, name: str = "cam0", rostopic: str | None = None) -> Camera:
        """The calibrated camera (model, intrinsics, resolution, the observations of the frames
        used), e.g. for a camchain file or a camera–IMU session."""
        observations = None if self.observations is None else self.observations.select(self.frames)
        return Camera(self.intrinsics, self.resolution, observations, self.model, name, rostopic=rostopic)


def _check_resolution(resolution) -> tuple[int, int]:
    if resolution is None:
        raise ValueError("the image resolution (width, height) in pixels is needed")
    try:
        width, height = resolution
    except (TypeError, ValueError):
        raise ValueError(f"resolution must be (width, height) in pixels, got {resolution!r}") from None
    if int(width) != width or int(height) != height or width < 1 or height < 1:
        raise ValueError(f"resolution must be two positive whole numbers of pixels (width, height), got {resolution!r}")
    return int(width), int(height)


def _kalibr_name(model: CameraModel) -> str:
    """Kalibr's name of a model (what a :class:`Camera` and a camchain file carry)."""
    return "pinhole-equi" if isinstance(model, Equidistant) else model.name


def _split_failures(fn: Callable[[Tensor], _R], index: Tensor) -> tuple[list[tuple[Tensor, _R]], list[int]]:
    """``fn(index)`` on all of ``index`` at once (one batched call); where it raises ValueError,
    on halves, recursively, down to the single items that fail. Returns the (indices, result)
    pieces that worked and the items that failed: a few bad frames cost O(bad · log F) calls."""
    try:
        return [(index, fn(index))], []
    except ValueError:
        if len(index) == 1:
            return [], [int(index[0])]
        half = len(index) // 2
        good_a, bad_a = _split_failures(fn, index[:half])
        good_b, bad_b = _split_failures(fn, index[half:])
        return good_a + good_b, bad_a + bad_b


def _too_few_frames(what: str, have: int, total: int, corners: int) -> ValueError:
    return ValueError(
        f"{what}: only {have} of {total} frames see at least {corners} corners of the target; "
        f"at least {MIN_FRAMES} frames (views from different directions) are needed"
    )


def initial_intrinsics(
    observations: TargetObservations,
    model: str | CameraModel = "pinhole-radtan",
    resolution: tuple[int, int] | None = None,
    *,
    min_corners: int = 8,
) -> Tensor:
    """A first guess (8,) [fx, fy, cx, cy, 0, 0, 0, 0] of a camera's intrinsics from its target
    observations, by Zhang's closed form with zero skew.

    Each frame's homography H ∝ K [r1 r2 t] (target plane → pixels) gives two linear constraints
    on the image of the absolute conic B = K⁻ᵀ K⁻¹: h1ᵀ B h2 = 0 and h1ᵀ B h1 = h2ᵀ B h2. With
    zero skew B has 5 entries up to scale; the frames' constraints (each frame's two rows scaled
    to unit norm, so every view counts alike) determine them by the smallest eigenvector, and
    fx, fy, cx, cy follow from B. Pixels are centred on the image and scaled by its half diagonal
    first, for conditioning.

    Distortion is not modelled here (the coefficients come out 0), and it biases the
    homographies of distorted pixels (a radtan k1 ≈ −0.3 shrinks the image edge by ~10 %), so
    only the corners in a central disc are used: radius half the half-diagonal, widened (to
    0.75, 1, then all corners) while fewer than 3 frames have ``min_corners`` corners in it.

    When the closed form is ill-conditioned (a null space of more than one dimension, a B that
    is not a conic of a camera, or the principal point further than a quarter of the width or
    height from the centre; e.g. views that are all nearly fronto-parallel), the principal point
    is put at the image centre and fx, fy come from the homographies with it fixed (fx = fy if
    even that fails). The model only names the distortion (its coefficients start at 0).

    Raises ValueError for fewer than 3 frames with ``min_corners`` corners (saying how many), or
    views that do not determine a focal length.
    """
    camera_model(model)
    width, height = _check_resolution(resolution)
    if min_corners < 4:
        raise ValueError(f"min_corners must be at least 4 (a homography), got {min_corners}")
    seen = observations.seen
    centre = torch.tensor([width / 2, height / 2], dtype=F64)
    scale = 0.5 * math.hypot(width, height)
    q = (observations.pixels - centre) / scale  # (F, N, 2), |q| = 1 at the image corners
    for fraction in CENTRAL_FRACTIONS:
        central = seen & (q.norm(dim=-1) <= fraction)
        frames = torch.nonzero(central.sum(-1) >= min_corners).flatten()
        if len(frames) >= MIN_FRAMES:
            break
    else:
        raise _too_few_frames("initial intrinsics", len(frames), len(observations), min_corners)
    plane = observations.target.points[:, :2].to(F64)

    def frame_homographies(index):
        return homography(plane.expand(len(index), -1, -1), q[index], central[index])

    pieces, _ = _split_failures(frame_homographies, frames)  # a degenerate (collinear) view adds nothing
    if sum(len(i) for i, _ in pieces) < MIN_FRAMES:
        raise ValueError(
            f"initial intrinsics: only {sum(len(i) for i, _ in pieces)} frames give a homography of the target; "
            f"at least {MIN_FRAMES} are needed"
        )
    H = torch.cat([h for _, h in pieces])
    H = H / H.flatten(1).norm(dim=-1)[:, None, None]
    (fx, fy, cx, cy), determined = _zhang(H)
    plausible = _plausible(fx, fy, cx, cy, width / scale, height / scale)
    if not (determined and plausible):
        focal = _focal_with_centre(H)
        if focal is not None:
            (fx, fy), cx, cy = focal, 0.0, 0.0
        elif not plausible:
            raise ValueError(
                "initial intrinsics: the views do not determine a focal length (are they all nearly fronto-parallel?); "
                "tilt the target in some frames, or pass initial intrinsics"
            )
        # else: the closed form, ill-conditioned but a camera's K, is the better of the two guesses.
    K = torch.zeros(INTRINSICS, dtype=F64)
    K[0], K[1] = fx * scale, fy * scale
    K[2], K[3] = cx * scale + width / 2, cy * scale + height / 2
    return K


def _conic_rows(H: Tensor, terms) -> Tensor:
    """The two rows per homography (K, 3, 3) of h1ᵀ B h2 = 0 and h1ᵀ B h1 − h2ᵀ B h2 = 0, for B
    spanned by ``terms``: functions (hi, hj) → the coefficient of one unknown in hiᵀ B hj."""

    def v(i, j):
        hi, hj = H[..., :, i], H[..., :, j]
        return torch.stack([term(hi, hj) for term in terms], -1)

    rows = torch.stack((v(0, 1), v(0, 0) - v(1, 1)), -2)  # (K, 2, unknowns)
    rows = rows / rows.norm(dim=-1, keepdim=True).clamp_min(1e-300)
    return rows.reshape(-1, rows.shape[-1])


def _null_vector(A: Tensor) -> tuple[Tensor, bool]:
    """The unit vector minimizing |A b|, and whether it is well determined: the second-smallest
    eigenvalue of AᵀA at least ``NULL_SPACE_GAP`` of the largest (its rows are unit vectors in
    normalized pixels, so the ratio does not depend on the image size or the number of views)."""
    eigenvalues, eigenvectors = torch.linalg.eigh(A.T @ A)
    return eigenvectors[:, 0], bool(eigenvalues[1] > NULL_SPACE_GAP * eigenvalues[-1])


def _zhang(H: Tensor) -> tuple[tuple[float, float, float, float], bool]:
    """(fx, fy, cx, cy) (in the normalized pixels of H) from B = [[B11, 0, B13], [0, B22, B23],
    [B13, B23, B33]] ∝ K⁻ᵀK⁻¹, NaN where B is not the conic of a camera, and whether the
    constraints determine B well (:func:`_null_vector`)."""
    nan = (math.nan,) * 4, False
    terms = (
        lambda a, b: a[..., 0] * b[..., 0],  # B11
        lambda a, b: a[..., 1] * b[..., 1],  # B22
        lambda a, b: a[..., 2] * b[..., 0] + a[..., 0] * b[..., 2],  # B13
        lambda a, b: a[..., 2] * b[..., 1] + a[..., 1] * b[..., 2],  # B23
        lambda a, b: a[..., 2] * b[..., 2],  # B33
    )
    b, determined = _null_vector(_conic_rows(H, terms))
    B11, B22, B13, B23, B33 = b.tolist()
    if B11 * B22 <= 0:
        return nan
    # K⁻ᵀK⁻¹ = [[1/fx², 0, −cx/fx²], [0, 1/fy², −cy/fy²], [·, ·, cx²/fx² + cy²/fy² + 1]], times λ.
    cx, cy = -B13 / B11, -B23 / B22
    lam = B33 - B13 * B13 / B11 - B23 * B23 / B22
    if lam / B11 <= 0 or lam / B22 <= 0:
        return nan
    return (math.sqrt(lam / B11), math.sqrt(lam / B22), cx, cy), determined


def _plausible(fx, fy, cx, cy, width, height) -> bool:
    """A camera's K: finite positive focal lengths within a factor 2 of each other, and the
    principal point near the image centre (``width``, ``height`` in the normalized pixels)."""
    values = (fx, fy, cx, cy)
    if not all(math.isfinite(v) for v in values) or fx <= 0 or fy <= 0:
        return False
    return 0.5 <= fx / fy <= 2 and abs(cx) <= PRINCIPAL_POINT_BAND * width and abs(cy) <= PRINCIPAL_POINT_BAND * height


def _focal_with_centre(H: Tensor) -> tuple[float, float] | None:
    """fx, fy with the principal point at the origin (the image centre): B = diag(1/fx², 1/fy², 1)
    up to scale; fx = fy from the same constraints when the two are not determined apart; None
    when the views give no positive focal length."""
    terms = (
        lambda a, b: a[..., 0] * b[..., 0],
        lambda a, b: a[..., 1] * b[..., 1],
        lambda a, b: a[..., 2] * b[..., 2],
    )
    rows = _conic_rows(H, terms)
    b, determined = _null_vector(rows)
    # B ∝ diag(1/fx², 1/fy², 1) up to a scale of either sign: the ratios B33/B11, B33/B22 are fx², fy².
    if determined and float(b[0] / b[2]) > 0 and float(b[1] / b[2]) > 0:
        fx, fy = float((b[2] / b[0]).sqrt()), float((b[2] / b[1]).sqrt())
        if 0.5 <= fx / fy <= 2:
            return fx, fy
    # fx = fy = f: w (a0 + a1) + a2 = 0 per row with w = 1/f², by least squares.
    a = rows[:, 0] + rows[:, 1]
    w = float(-(a * rows[:, 2]).sum() / (a * a).sum().clamp_min(1e-300))
    if not (math.isfinite(w) and w > 0):
        return None
    return 1 / math.sqrt(w), 1 / math.sqrt(w)


# --- the Levenberg–Marquardt problem ---------------------------------------------------------


@dataclass
class _Corners:
    """The detected corners of the frames used, one per row: local frame (M,), target point
    (M, 3), pixel (M, 2)."""

    frame: Tensor
    points: Tensor
    pixels: Tensor


def _flatten(points: Tensor, pixels: Tensor) -> tuple[_Corners, Tensor]:
    seen = torch.isfinite(pixels).all(-1)
    frame, corner = torch.nonzero(seen, as_tuple=True)
    return _Corners(frame, points.to(F64)[corner], pixels[frame, corner].to(F64)), corner


def _linearize(model: CameraModel, K: Tensor, poses: Tensor, c: _Corners) -> tuple[Tensor, Tensor, Tensor]:
    """Residuals (M, 2) [px] and their Jacobians by the left pose perturbation (M, 2, 6) and the
    intrinsics (M, 2, 8)."""
    R, t = poses[c.frame, :3, :3], poses[c.frame, :3, 3]
    Y = (R @ c.points.unsqueeze(-1)).squeeze(-1) + t  # corners in the camera frame
    uv, J_point, J_K = model.project(Y, K, jacobians=True)
    J_pose = torch.cat((J_point, -J_point @ so3.hat(Y)), -1)  # ∂Y/∂[v, ω] = [I, −Y^]
    return uv - c.pixels, J_pose, J_K


def _residuals(model: CameraModel, K: Tensor, poses: Tensor, c: _Corners) -> Tensor:
    R, t = poses[c.frame, :3, :3], poses[c.frame, :3, 3]
    return model.project((R @ c.points.unsqueeze(-1)).squeeze(-1) + t, K) - c.pixels


def _huber(r: Tensor, scale: float | None) -> tuple[Tensor, Tensor]:
    """(cost per corner ρ(|r|) (M,), IRLS weight (M,)): |r|² and 1 without a loss; Huber on the
    2-D norm, ρ = |r|² inside ``scale`` and 2·scale·|r| − scale² outside (weight scale/|r|)."""
    sq = r.square().sum(-1)
    if scale is None:
        return sq, torch.ones_like(sq)
    norm = sq.sqrt()
    outside = norm > scale
    cost = torch.where(outside, 2 * scale * norm - scale * scale, sq)
    weight = torch.where(outside, scale / norm.clamp_min(1e-300), torch.ones_like(norm))
    return cost, weight


def _normal_blocks(r, J_pose, J_K, weight, frame, frames) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
    """The blocks of JᵀWJ and JᵀWr: U (F, 6, 6), W (F, 6, 8), V (8, 8), g_pose (F, 6), g_K (8,)."""
    wJp = J_pose * weight[:, None, None]
    wJk = J_K * weight[:, None, None]
    U = torch.zeros(frames, POSE_DOF, POSE_DOF, dtype=F64).index_add_(0, frame, wJp.transpose(-1, -2) @ J_pose)
    W = torch.zeros(frames, POSE_DOF, INTRINSICS, dtype=F64).index_add_(0, frame, wJp.transpose(-1, -2) @ J_K)
    V = torch.einsum("mai,maj->ij", wJk, J_K)
    g_pose = torch.zeros(frames, POSE_DOF, dtype=F64).index_add_(0, frame, torch.einsum("mai,ma->mi", wJp, r))
    g_K = torch.einsum("mai,ma->i", wJk, r)
    return U, W, V, g_pose, g_K


def _scaled_solve(S: Tensor, b: Tensor) -> Tensor:
    """S⁻¹ b for the symmetric 8 × 8 S with Jacobi scaling (fx ~ 10² px and k2 ~ 10⁻¹ put its
    diagonal over many decades)."""
    d = S.diagonal(dim1=-2, dim2=-1).clamp_min(1e-300).rsqrt()
    Sn = S * d[..., :, None] * d[..., None, :]
    if b.dim() == 1:
        return torch.linalg.solve(Sn, b * d) * d
    return torch.linalg.solve(Sn, b * d[:, None]) * d[:, None]


def _schur_solve(U, W, V, g_pose, g_K, damping: float) -> tuple[Tensor, Tensor]:
    """The step of (A + λ diag A) δ = −g for A = [[U, W], [Wᵀ, V]] (block-diagonal U), by
    eliminating the pose blocks: see the module docstring."""
    if damping:
        U = U + damping * torch.diag_embed(U.diagonal(dim1=-2, dim2=-1))
        V = V + damping * torch.diag(V.diagonal())
    # U_f⁻¹ [W_f g_f] in one batched solve.
    UinvWg = torch.linalg.solve(U, torch.cat((W, g_pose.unsqueeze(-1)), -1))
    Uinv_W, Uinv_g = UinvWg[..., :INTRINSICS], UinvWg[..., INTRINSICS]
    S = V - torch.einsum("fpi,fpj->ij", W, Uinv_W)
    rhs = -g_K + torch.einsum("fpi,fp->i", W, Uinv_g)
    d_K = _scaled_solve(S, rhs)
    d_pose = -(Uinv_g + Uinv_W @ d_K)
    return d_pose, d_K


def reprojection_step(
    points: Tensor,
    pixels: Tensor,
    intrinsics: Tensor,
    poses: Tensor,
    model: str | CameraModel = "pinhole-radtan",
    damping: float = 0.0,
    weights: Tensor | None = None,
) -> tuple[Tensor, Tensor]:
    """One (Levenberg–Marquardt) step of :func:`calibrate_intrinsics`, by the Schur complement.

    points: (N, 3) the target's corners [m]; pixels: (F, N, 2) their detections [px], NaN where
    unseen; intrinsics: (8,); poses: (F, 4, 4) T_CT; weights: (F, N) per-corner weights (default
    1, the robust loss's IRLS weights in the fit). Solves

        (JᵀWJ + λ diag(JᵀWJ)) δ = −JᵀW r,   λ = ``damping``,

    for the residuals r = π(T_CT X; θ) − z and the parameters (δ_f (6,) per frame, δθ (8,)),
    eliminating the 6 × 6 pose blocks. Returns (δ poses (F, 6) [v, ω], applied as
    T_CT ← Exp(δ_f) T_CT, δ intrinsics (8,))."""
    model = camera_model(model)
    corners, corner = _flatten(points, pixels)
    r, J_pose, J_K = _linearize(model, intrinsics.to(F64), poses.to(F64), corners)
    w = torch.ones(len(r), dtype=F64) if weights is None else weights.to(F64)[corners.frame, corner]
    blocks = _normal_blocks(r, J_pose, J_K, w, corners.frame, len(pixels))
    return _schur_solve(*blocks, damping)


def _initial_poses(observations: TargetObservations, frames: Tensor, K: Tensor, model: CameraModel):
    """T_CT (F', 4, 4) of the frames whose pose :func:`target_pose` finds (finite), their indices,
    and the indices of those it refuses."""
    target = observations.target

    def poses(index):
        try:
            pose = target_pose(target, observations.pixels[index], K, model).pose
        except RuntimeError as error:
            # torch.linalg refuses NaN (a first guess far off can put corners behind the camera in
            # target_pose's Gauss–Newton): that view's pose failed like any other.
            raise ValueError(str(error)) from None
        bad = ~torch.isfinite(pose.flatten(1)).all(-1)
        if bool(bad.any()):
            if len(index) == 1:
                raise ValueError("not a finite pose")
            # Split on: the finite ones come back from the halves.
            raise ValueError("some poses are not finite")
        return pose

    pieces, failed = _split_failures(poses, frames)
    if not pieces:
        return torch.zeros(0, 4, 4, dtype=F64), torch.zeros(0, dtype=torch.int64), sorted(failed)
    index = torch.cat([i for i, _ in pieces])
    pose = torch.cat([p for _, p in pieces])
    order = torch.argsort(index)
    return pose[order], index[order], sorted(failed)


def calibrate_intrinsics(
    observations: TargetObservations,
    model: str | CameraModel = "pinhole-radtan",
    resolution: tuple[int, int] | None = None,
    initial: Tensor | None = None,
    *,
    min_corners: int = 12,
    max_iterations: int = 30,
    loss: float | None = None,
    progress: bool = False,
    function_tolerance: float = 1e-10,
) -> IntrinsicsResult:
    """A camera's intrinsics from its observations of a planar target (see the module docstring).

    observations: the detections, frame by frame; model: "pinhole-radtan" or "pinhole-equi"
    (alias "equidistant"); resolution: (width, height) [px]; initial: (8,) a first guess
    (default :func:`initial_intrinsics`). Frames with fewer than ``min_corners`` detected corners,
    and frames whose pose :func:`~torchspline.targets.target_pose` cannot find, are skipped and
    listed in :attr:`IntrinsicsResult.skipped`.

    Levenberg–Marquardt (Marquardt's scaled damping λ·diag, updated by the gain ratio) over the
    intrinsics and every frame's pose, at most ``max_iterations`` steps, stopping when an accepted
    step lowers the cost by less than ``function_tolerance`` relative. ``loss``: a Huber scale
    [px] on each corner's 2-D residual norm (iteratively reweighted least squares), or None for
    plain least squares. ``progress``: a line (or bar) per iteration on stderr.

    Raises ValueError for fewer than 3 usable frames, saying how many there are.
    """
    cam = camera_model(model)
    width, height = _check_resolution(resolution)
    if not isinstance(observations, TargetObservations):
        raise ValueError(f"observations must be TargetObservations, got {type(observations).__name__}")
    if int(min_corners) != min_corners or min_corners < 4:
        raise ValueError(f"min_corners must be a whole number ≥ 4 (a pose needs 4 corners), got {min_corners}")
    if int(max_iterations) != max_iterations or max_iterations < 0:
        raise ValueError(f"max_iterations must be a whole number ≥ 0, got {max_iterations}")
    if loss is not None and not (math.isfinite(loss) and loss > 0):
        raise ValueError(f"loss must be None or a positive Huber scale in pixels, got {loss}")
    counts = observations.seen.sum(-1)
    enough = torch.nonzero(counts >= min_corners).flatten()
    skipped = {"too_few_corners": tuple(torch.nonzero(counts < min_corners).flatten().tolist())}
    if len(enough) < MIN_FRAMES:
        raise _too_few_frames("calibrate_intrinsics", len(enough), len(observations), min_corners)
    if initial is None:
        K = initial_intrinsics(observations.select(enough), cam, (width, height))
    else:
        K = torch.as_tensor(initial, dtype=F64).clone()
        if K.shape != (INTRINSICS,) or not bool(torch.isfinite(K).all()) or not (K[0] > 0 and K[1] > 0):
            raise ValueError(f"initial must be {INTRINSICS} finite intrinsics with fx, fy > 0, got {K.tolist()}")
    K0 = K.clone()
    poses, frames, failed = _initial_poses(observations, enough, K, cam)
    skipped["pose_failed"] = tuple(failed)
    if len(frames) < MIN_FRAMES:
        raise ValueError(
            f"calibrate_intrinsics: the target pose was found in only {len(frames)} of the {len(enough)} frames with "
            f"at least {min_corners} corners; at least {MIN_FRAMES} are needed"
        )
    corners, corner = _flatten(observations.target.points, observations.pixels[frames])
    F = len(frames)
    M = len(corner)
    params = INTRINSICS + POSE_DOF * F
    if 2 * M <= params:
        raise ValueError(f"calibrate_intrinsics: {M} corners (2M = {2 * M}) cannot determine {params} parameters")

    r = _residuals(cam, K, poses, corners)
    cost = 0.5 * float(_huber(r, loss)[0].sum())
    initial_rms = float(r.square().mean().sqrt())
    damping, nu = 1e-4, 2.0
    termination, converged, iterations = "max_iterations", False, 0
    bar = _progress(max_iterations, "intrinsics (Levenberg–Marquardt)", enabled=progress, every=1)
    if not math.isfinite(cost):
        raise ValueError("calibrate_intrinsics: the initial reprojection error is not finite (corners behind the camera?)")
    if max_iterations == 0:
        termination = "no iterations asked for"
    while iterations < max_iterations:
        r, J_pose, J_K = _linearize(cam, K, poses, corners)
        _, weight = _huber(r, loss)
        U, W, V, g_pose, g_K = _normal_blocks(r, J_pose, J_K, weight, corners.frame, F)
        accepted = False
        while not accepted:
            d_pose, d_K = _schur_solve(U, W, V, g_pose, g_K, damping)
            K_new = K + d_K
            poses_new = se3.exp(d_pose) @ poses
            r_new = _residuals(cam, K_new, poses_new, corners)
            new_cost = 0.5 * float(_huber(r_new, loss)[0].sum())
            # The decrease the damped quadratic model predicts: ½ δᵀ(λ D δ − g).
            D_pose, D_K = U.diagonal(dim1=-2, dim2=-1), V.diagonal()
            predicted = 0.5 * float(
                (d_pose * (damping * D_pose * d_pose - g_pose)).sum() + (d_K * (damping * D_K * d_K - g_K)).sum()
            )
            if math.isfinite(new_cost) and new_cost < cost:
                accepted = True
                gain = (cost - new_cost) / predicted if predicted > 0 else 1.0
                damping *= max(1 / 3, 1 - (2 * gain - 1) ** 3)
                nu = 2.0
            else:
                damping *= nu
                nu *= 2
                if damping > 1e16:
                    break
        if not accepted:
            termination, converged = "no step lowers the cost (at a minimum)", True
            break
        iterations += 1
        decrease = (cost - new_cost) / max(cost, 1e-300)
        K, poses, cost = K_new, se3.normalize(poses_new), new_cost
        bar.update(1)
        bar.set_postfix(cost=f"{cost:.6g}", rms_px=f"{float(r_new.square().mean().sqrt()):.4f}", damping=f"{damping:.1e}")
        if decrease < function_tolerance:
            termination, converged = f"converged (relative cost decrease {decrease:.1e} < {function_tolerance:g})", True
            break
    bar.close()

    # The covariance at the estimate: the undamped Schur complement, the weights of the estimate.
    r, J_pose, J_K = _linearize(cam, K, poses, corners)
    _, weight = _huber(r, loss)
    U, W, V, g_pose, g_K = _normal_blocks(r, J_pose, J_K, weight, corners.frame, F)
    S = V - torch.einsum("fpi,fpj->ij", W, torch.linalg.solve(U, W))
    sigma2 = float((weight[:, None] * r.square()).sum()) / (2 * M - params)
    covariance = sigma2 * _scaled_solve(S, torch.eye(INTRINSICS, dtype=F64))
    covariance = 0.5 * (covariance + covariance.T)
    std = covariance.diagonal().clamp_min(0).sqrt()
    correlation = covariance / (std[:, None] * std[None, :]).clamp_min(1e-300)
    return IntrinsicsResult(
        intrinsics=K,
        std=std,
        correlation=correlation,
        covariance=covariance,
        poses=poses,
        frames=frames,
        residuals=r,
        residual_frames=frames[corners.frame],
        residual_corners=corner,
        pixels=corners.pixels,
        reprojection_rms_px=float(r.square().mean().sqrt()),
        sigma2=sigma2,
        iterations=iterations,
        termination=termination,
        converged=converged,
        skipped=skipped,
        model=_kalibr_name(cam),
        resolution=(width, height),
        initial=K0,
        initial_rms_px=initial_rms,
        observations=observations,
    )
