"""Detect the corners of a calibration target in an image, with OpenCV.

    import torchspline as ts
    target = ts.io.read_target_yaml("target.yaml")
    pixels = ts.detection.detect_target(image, target)     # (N, 2) float64 px, NaN = not seen

:func:`detect_target` returns the pixels of the target's N corners in :attr:`CalibrationTarget.points`
order, ready for :class:`~torchspline.targets.TargetObservations` or
:func:`~torchspline.targets.target_pose`.

Why OpenCV. OpenCV (``opencv-python-headless``) is a maintained library with wheels for every
platform, and it has both detectors needed here: ``cv2.aruco`` decodes AprilTag 36h11 (the tags of
Kalibr's AprilGrid) and ``cv2.findChessboardCornersSB`` finds checkerboards. The alternative, the
``aprilgrid`` package (pure Python on OpenCV, made for Kalibr's grid), found all 36 tags of both
EuRoC frames too, as accurately (target_pose RMS 0.124 / 0.111 px on cam0 / cam1, against this
module's 0.123 / 0.111 px) and no faster (41–46 ms a frame against ~30–40 ms), but it is one
person's project, depends on the GUI build ``opencv-python`` (which conflicts with the headless
wheel in one environment) and has no checkerboard: OpenCV alone is one dependency fewer. Of
OpenCV's own refinements, aruco's ``CORNER_REFINE_SUBPIX`` left the corners at 1.6 px RMS and
``CORNER_REFINE_APRILTAG`` at 0.31 px with only 80–100 of the 144 corners, in 130–150 ms;
``cv2.cornerSubPix`` on the grid's X junctions (below) is both the most accurate and fast.

AprilGrid. Kalibr's tags are tag36h11 with a black border two bits wide (Kalibr's
``blackTagBorder: 2``); OpenCV's default of one bit finds almost none of them. Kalibr's grid
puts a small black square between the corners of four neighbouring tags, so every tag corner is
a checkerboard-like X junction: the detector's corners are refined with ``cv2.cornerSubPix`` in a
window scaled to the tag's size in the image. A tag id beyond the grid (a false decoding, or a
tag of another board) is ignored, and so is a tag whose position does not agree with the other
tags' (see :func:`_consistent_tags`): a false decoding of clutter has no neighbours where the
grid puts them. A frame with a single tag therefore gives no corners.

Checkerboard. ``cv2.findChessboardCornersSB`` finds the rows × cols inner corners; it returns
them in one of the grid's symmetric orders, which :func:`_order_checkerboard` normalizes (see
there for what the board itself can and cannot tell apart).

Needs the optional extra: ``pip install 'torchspline[vision]'`` (opencv-python-headless);
importing torchspline does not, and without it :func:`detect_target` raises
:class:`DetectorUnavailable`.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor

from .targets import CalibrationTarget

__all__ = ["DetectorUnavailable", "detect_target"]

_INSTALL = "pip install 'torchspline[vision]' (or: pip install opencv-python-headless)"

_DETECTOR_CHOICE = "OpenCV's aruco, not the aprilgrid package: see the module docstring of torchspline.detection"


class DetectorUnavailable(ImportError):
    """OpenCV (the ``vision`` extra) is not installed, or lacks what the detector needs."""


def _cv2():
    """The cv2 module, imported on first use (importing torchspline must not need it)."""
    try:
        import cv2
    except ImportError as error:
        raise DetectorUnavailable(f"detecting target corners needs OpenCV: {_INSTALL}") from error
    if not hasattr(cv2, "aruco") or not hasattr(cv2, "findChessboardCornersSB"):
        raise DetectorUnavailable(f"OpenCV {cv2.__version__} lacks cv2.aruco or cv2.findChessboardCornersSB; {_INSTALL}")
    return cv2


def detect_target(image, target: CalibrationTarget, *, refine: bool = True, channels: str = "rgb") -> Tensor:
    """The pixels (N, 2) float64 [px] of ``target``'s N corners in ``image``, in
    ``target.points`` order, NaN where a corner was not detected.

    image: a numpy array or tensor (H, W) grayscale, or (H, W, 3) / (H, W, 4) colour, uint8 or
    uint16, any size; ``channels``: the colour order, "rgb" (RGB / RGBA, as PIL and imageio read
    images) or "bgr" (BGR / BGRA, as ``cv2.imread`` and :func:`torchspline.io.image_source` give them). A 16-bit image is scaled to 8 bits by its maximum for the detection (so a
    10- or 12-bit image in a 16-bit container is not nearly black), and the sub-pixel refinement
    runs on the full-precision image. Pixel (0, 0) is the centre of the top-left pixel; u runs
    along a row, v down the columns.

    target: an AprilGrid (``CalibrationTarget.aprilgrid``: tag i's corner c at 4·i + c, c = 0..3
    counter-clockwise from the tag's origin, as Kalibr numbers tags and ``ts.io`` reads corner
    files) or a checkerboard (``CalibrationTarget.checkerboard``: inner corner (i, j) at
    i·cols + j). refine: refine the corners to sub-pixel accuracy (``cv2.cornerSubPix``); without
    it an AprilGrid's corners are the tag detector's (about a pixel off).

    Raises ValueError for an unsupported target layout or image shape / dtype, and
    :class:`DetectorUnavailable` without OpenCV.
    """
    if not isinstance(target, CalibrationTarget):
        raise TypeError(f"detect_target needs a CalibrationTarget, got {type(target).__name__}")
    if target.layout not in ("aprilgrid", "checkerboard"):
        raise ValueError(f"detect_target finds AprilGrids and checkerboards, not a target of layout {target.layout!r}")
    if channels not in ("rgb", "bgr"):
        raise ValueError(f"channels must be 'rgb' or 'bgr', got {channels!r}")
    cv2 = _cv2()
    gray8, gray_full = _grayscale(cv2, image, channels)
    if target.layout == "aprilgrid":
        pixels = _detect_aprilgrid(cv2, gray8, gray_full, target, refine)
    else:
        pixels = _detect_checkerboard(cv2, gray8, gray_full, target, refine)
    return torch.from_numpy(pixels)


def _grayscale(cv2, image, channels: str = "rgb") -> tuple[np.ndarray, np.ndarray]:
    """(gray 8-bit (H, W) uint8 for the detectors, gray (H, W) float32 at full precision for the
    refinement) of an image (H, W), (H, W, 3) or (H, W, 4) in the order ``channels``, uint8 or uint16."""
    if isinstance(image, Tensor):
        image = image.detach().cpu().numpy()
    image = np.asarray(image)
    if image.dtype not in (np.uint8, np.uint16):
        raise ValueError(f"detect_target needs a uint8 or uint16 image, got {image.dtype}")
    if image.ndim == 3 and image.shape[2] == 1:
        image = image[:, :, 0]
    if not (image.ndim == 2 or (image.ndim == 3 and image.shape[2] in (3, 4))):
        raise ValueError(f"detect_target needs an image (H, W), (H, W, 3) or (H, W, 4), got {image.shape}")
    if image.shape[0] < 8 or image.shape[1] < 8:
        raise ValueError(f"detect_target needs an image of at least 8 × 8 pixels, got {image.shape}")
    image = np.ascontiguousarray(image)
    if image.ndim == 3:
        # cvtColor keeps the dtype; float32 first so that the 16-bit luma is not rounded.
        if channels == "rgb":
            code = cv2.COLOR_RGB2GRAY if image.shape[2] == 3 else cv2.COLOR_RGBA2GRAY
        else:
            code = cv2.COLOR_BGR2GRAY if image.shape[2] == 3 else cv2.COLOR_BGRA2GRAY
        full = cv2.cvtColor(image.astype(np.float32), code)
    else:
        full = image.astype(np.float32)
    if image.dtype == np.uint8:
        gray8 = full.round().clip(0, 255).astype(np.uint8) if image.ndim == 3 else image
    else:
        peak = max(float(full.max()), 1.0)
        gray8 = (full * (255.0 / peak)).round().clip(0, 255).astype(np.uint8)
    return gray8, full


# --- AprilGrid ---------------------------------------------------------------------------------

# Detector settings, tuned on EuRoC's real frames of Kalibr's grid (752 × 480, tags ~35 px):
# a 2-bit border (Kalibr's); up to 5 bit errors corrected (tag36h11's minimum Hamming distance is
# 11, so 5 is still unambiguous — the default 3 loses a few tags of a blurred frame, and a false
# decoding is caught by the grid check); candidates closer than OpenCV's default allows are kept
# (the small squares of the grid touch the tags, so a tag's inner and outer contours both
# appear: the duplicates are merged by id).
_ARUCO_SETTINGS = (
    {"adaptiveThreshConstant": 7.0},
    {"adaptiveThreshConstant": 12.0},
)


def _aruco_detectors(cv2):
    dictionary = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_APRILTAG_36h11)
    detectors = []
    for settings in _ARUCO_SETTINGS:
        parameters = cv2.aruco.DetectorParameters()
        parameters.markerBorderBits = 2
        parameters.errorCorrectionRate = 1.0
        parameters.minMarkerDistanceRate = 0.0
        for name, value in settings.items():
            setattr(parameters, name, value)
        detectors.append(cv2.aruco.ArucoDetector(dictionary, parameters))
    return detectors


def _detect_aprilgrid(cv2, gray8, gray_full, target, refine) -> np.ndarray:
    n_tags = target.rows * target.cols
    tags: dict[int, np.ndarray] = {}  # id → (4, 2) corners in our numbering
    for detector in _aruco_detectors(cv2):
        if len(tags) == n_tags:
            break  # the second threshold only looks for the tags the first one missed
        corners, ids, _ = detector.detectMarkers(gray8)
        if ids is None:
            continue
        for quad, tag in zip(corners, ids.ravel()):
            tag = int(tag)
            if not 0 <= tag < n_tags:
                continue  # not a tag of this grid: a false decoding or another board
            # aruco lists a tag's corners clockwise in the image from the top-left of its tag
            # image; Kalibr's corner 0 (the tag's origin on the target) is aruco's second, and
            # Kalibr's counter-clockwise order on the target is aruco's 1, 0, 3, 2 (OpenCV's
            # tag36h11 bit layout is the mirror image of Kalibr's, whose target y axis points
            # up the printed tag). Checked on EuRoC's frames: target_pose fits this order to
            # ~0.2 px, the seven other orders of a tag's corners to more than 20 px.
            quad = quad.reshape(4, 2)[[1, 0, 3, 2]].astype(np.float64)
            # Duplicates (the same tag's inner and outer contour, or both settings): the larger
            # quadrilateral is the tag's outer edge, where the grid's corners are.
            if tag not in tags or _perimeter(quad) > _perimeter(tags[tag]):
                tags[tag] = quad
    tags = _consistent_tags(target, tags)
    pixels = np.full((len(target), 2), np.nan)
    if not tags:
        return pixels
    if refine:
        tags = _refine_tag_corners(cv2, gray_full, tags, target)
    for tag, quad in tags.items():
        pixels[4 * tag : 4 * tag + 4] = quad
    return pixels


def _perimeter(quad: np.ndarray) -> float:
    return float(np.linalg.norm(quad - np.roll(quad, 1, axis=0), axis=1).sum())


def _tag_plane(target: CalibrationTarget, tag: int) -> np.ndarray:
    """(4, 2) the corners of one tag on the target plane [m]."""
    return target.points[4 * tag : 4 * tag + 4, :2].double().numpy()


def _consistent_tags(target: CalibrationTarget, tags: dict[int, np.ndarray]) -> dict[int, np.ndarray]:
    """The tags whose position in the image agrees with at least one other detected tag's.

    Each tag's four corners give a homography of the target plane; a neighbour's centre
    predicted by it must lie within a third of the tag's size (in pixels) of where that
    neighbour was detected. A tag decoded with a wrong id sits at least one grid pitch (1 +
    tagSpacing tag sizes) from where its id belongs, so no other tag confirms it. The tolerance
    grows with the distance on the grid (the homography of one tag extrapolates the plane's
    perspective and the lens' distortion less well farther away), up to two pitches' worth.
    """
    if len(tags) < 2:
        return {}
    ids = sorted(tags)
    plane_centres = np.stack([_tag_plane(target, i).mean(0) for i in ids])
    image_centres = np.stack([tags[i].mean(0) for i in ids])
    side = float(np.linalg.norm(_tag_plane(target, ids[0])[1] - _tag_plane(target, ids[0])[0]))
    pitch = float(np.linalg.norm(_tag_plane(target, 1)[0] - _tag_plane(target, 0)[0])) if target.cols > 1 else side
    keep = {}
    for a, tag in enumerate(ids):
        H = _quad_homography(_tag_plane(target, tag), tags[tag])
        if H is None:
            continue
        predicted = _apply(H, plane_centres)
        size_px = _perimeter(tags[tag]) / 4
        grid_distance = np.linalg.norm(plane_centres - plane_centres[a], axis=1) / max(pitch, side)
        tolerance = size_px / 3 * np.clip(grid_distance, 1.0, 2.0)
        agrees = np.linalg.norm(predicted - image_centres, axis=1) < tolerance
        agrees[a] = False
        if agrees.any():
            keep[tag] = tags[tag]
    return keep


def _tag_spacing(target: CalibrationTarget) -> float:
    """The gap between tags as a fraction of the tag's side (Kalibr's tagSpacing)."""
    tag0 = _tag_plane(target, 0)
    side = float(tag0[1, 0] - tag0[0, 0])
    if target.cols > 1:
        return float(_tag_plane(target, 1)[0, 0] - tag0[1, 0]) / side
    return float(_tag_plane(target, target.cols)[0, 1] - tag0[3, 1]) / side


def _quad_homography(plane: np.ndarray, image: np.ndarray) -> np.ndarray | None:
    """The 3 × 3 homography from 4 plane points to 4 image points (exact), None if degenerate."""
    A = []
    for (x, y), (u, v) in zip(plane, image):
        A.append([x, y, 1, 0, 0, 0, -u * x, -u * y, -u])
        A.append([0, 0, 0, x, y, 1, -v * x, -v * y, -v])
    _, s, vh = np.linalg.svd(np.asarray(A))
    if s[-2] <= 1e-12 * s[0]:
        return None
    return vh[-1].reshape(3, 3)


def _apply(H: np.ndarray, points: np.ndarray) -> np.ndarray:
    p = np.c_[points, np.ones(len(points))] @ H.T
    return p[:, :2] / p[:, 2:]


def _refine_tag_corners(cv2, gray_full, tags, target) -> dict[int, np.ndarray]:
    """The tags' corners refined with cornerSubPix, each corner in a window scaled to the tag's
    shorter edge at that corner (in pixels).

    Why the shorter edge: a tag corner is an X-junction with the grid's small corner square, whose
    other corners lie a gap (tagSpacing · the tag's side) away along the tag's edges. In an
    oblique view the gap shrinks along one edge; a window reaching past it locks onto the corner
    square's far corner (measured: 3–5 px off in such views). The window stays inside the gap
    along both edges; for a frontal view it is ``_WINDOW_FRACTION`` of the tag's side."""
    refined = {}
    criteria = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 40, 1e-3)
    h, w = gray_full.shape
    fraction = _WINDOW_FRACTION * min(1.0, _tag_spacing(target) / 0.3)
    for tag, quad in tags.items():
        out = np.full((4, 2), np.nan)
        for c in range(4):
            shorter = min(np.linalg.norm(quad[c] - quad[c - 1]), np.linalg.norm(quad[(c + 1) % 4] - quad[c]))
            half = int(np.clip(round(fraction * shorter), 2, 12))
            u, v = quad[c]
            if not (half + 1 <= u < w - half - 1 and half + 1 <= v < h - half - 1):
                continue  # its window leaves the image: no reliable refinement, not reported
            start = quad[c].astype(np.float32)
            point = start.reshape(1, 1, 2).copy()
            cv2.cornerSubPix(gray_full, point, (half, half), (-1, -1), criteria)
            moved = float(np.linalg.norm(point.reshape(2) - start))
            # Not reported: a corner cornerSubPix left exactly where it started (its window held no
            # junction to converge to: the guess was off by more than the window, and is all there
            # is, pixels off), and one that ended more than a window from the guess (cornerSubPix
            # moves its window as it iterates: it walked to another junction).
            if 0.0 < moved <= half:
                out[c] = point.reshape(2)
        refined[tag] = out
    return refined


# cornerSubPix's half window as a fraction of the tag's side in pixels, for Kalibr's usual gap
# of 0.3 tag sides (scaled down for a narrower gap, so that the window stays inside the gap's
# small square and the tag's 2-bit border). On EuRoC's frames (tags ~35 px, gap 0.3) the RMS of
# target_pose is 0.124 / 0.111 px (cam0 / cam1) for 0.15–0.2, 0.13 / 0.22 at 0.12, 0.7 at 0.09
# and 0.66 / 0.26 at 0.25 (the window then reaches the next edges).
_WINDOW_FRACTION = 0.17


# --- checkerboard ------------------------------------------------------------------------------


def _detect_checkerboard(cv2, gray8, gray_full, target, refine) -> np.ndarray:
    rows, cols = target.rows, target.cols
    pixels = np.full((len(target), 2), np.nan)
    if rows < 2 or cols < 2:
        raise ValueError(f"detect_target finds checkerboards of at least 2 × 2 inner corners, got {rows} × {cols}")
    flags = cv2.CALIB_CB_NORMALIZE_IMAGE | cv2.CALIB_CB_EXHAUSTIVE
    found, corners = cv2.findChessboardCornersSB(gray8, (cols, rows), flags=flags)
    if not found or corners is None or len(corners) != rows * cols:
        return pixels
    grid = corners.reshape(rows, cols, 2).astype(np.float64)
    grid = _order_checkerboard(gray_full, grid)
    if grid is None:
        return pixels
    corners = grid.reshape(-1, 2)
    if refine:
        # findChessboardCornersSB's corners are biased by up to ~0.4 px where the board's edges
        # run along the pixel rows or columns (rendered boards, 0° and 90°); cornerSubPix on the
        # full-precision image brings them to ~0.1 px at every angle. Its window: a sixth of a
        # square, so that it holds one X junction.
        square = float(np.median(np.linalg.norm(np.diff(grid, axis=1), axis=-1)))
        half = int(np.clip(round(_WINDOW_FRACTION * square), 2, 12))
        points = corners.astype(np.float32).reshape(-1, 1, 2).copy()
        criteria = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 40, 1e-3)
        cv2.cornerSubPix(gray_full, points, (half, half), (-1, -1), criteria)
        corners = points.reshape(-1, 2).astype(np.float64)
    return corners


def _order_checkerboard(gray, grid: np.ndarray) -> np.ndarray | None:
    """The corner grid (rows, cols, 2) in the target's order, from OpenCV's.

    Of the grid's symmetries that keep its shape (flips, a half turn, and for a square board the
    quarter turns and transposes), the order kept is the one where
    1. the target's z axis points towards the camera, as on an AprilGrid: x (along a row, j) and
       y (down the rows, i) appear counter-clockwise in the image, x to the right and y up for a
       board held upright (a mirrored order would be a view from behind the board);
    2. the square between corners (0, 0) and (1, 1) — the one diagonally inside corner 0, the
       same colour as the board's corner square outside it — is black. This tells the half turn
       apart when rows + cols is odd (then the two ends of the board differ in colour); when
       rows + cols is even it cannot (the board is symmetric under the half turn), and
    3. the remaining ambiguity is settled by the image: corner 0 is the candidate nearest the
       image's bottom-left corner (for an upright board: the origin at the bottom-left, as an
       AprilGrid's). A board turned by more than 90° in the image then gets the other order.
    """
    rows, cols = grid.shape[:2]
    candidates = [grid, grid[::-1], grid[:, ::-1], grid[::-1, ::-1]]
    if rows == cols:
        t = grid.transpose(1, 0, 2)
        candidates += [t, t[::-1], t[:, ::-1], t[::-1, ::-1]]
    scored = []
    h = gray.shape[0]
    for g in candidates:
        dx, dy = g[0, 1] - g[0, 0], g[1, 0] - g[0, 0]
        # (u right, v down): x right and y up give dx × dy = dx_u·dy_v − dx_v·dy_u < 0.
        if dx[0] * dy[1] - dx[1] * dy[0] >= 0:
            continue
        centre = g[:2, :2].reshape(4, 2).mean(0)
        inside = _sample(gray, centre)
        # The squares beside it along a row and a column have the other colour.
        neighbours = [_sample(gray, centre + dx), _sample(gray, centre + dy)]
        contrast = np.nanmean(neighbours) - inside if not np.isnan(neighbours).all() else np.nan
        black_first = 0 if np.isnan(contrast) else (0 if contrast > 0 else 1)
        corner = g[0, 0]
        scored.append((black_first if (rows + cols) % 2 else 0, corner[0] - (corner[1] - h), g))
    if not scored:
        return None
    scored.sort(key=lambda s: (s[0], s[1]))
    return np.ascontiguousarray(scored[0][2])


def _sample(gray: np.ndarray, point: np.ndarray) -> float:
    """The image's mean in a 3 × 3 patch around ``point``, NaN outside the image."""
    u, v = int(round(point[0])), int(round(point[1]))
    h, w = gray.shape
    if not (1 <= u < w - 1 and 1 <= v < h - 1):
        return float("nan")
    return float(gray[v - 1 : v + 2, u - 1 : u + 2].mean())
