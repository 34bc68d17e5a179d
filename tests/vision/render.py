"""A test renderer of Kalibr AprilGrids: images of the grid through a pinhole-radtan camera, each
pixel row from its own pose (a rolling shutter), and the true pixels of its corners.

The texture. Tag i of a rows × cols grid is tag36h11 code i (OpenCV's
``DICT_APRILTAG_36h11``, the AprilTag library's codes that Kalibr prints), drawn as Kalibr prints
it: 6 × 6 data bits inside a black border two bits wide, so a tag of side s is 10 × 10 cells of
s/10; white gaps of ``tag_spacing``·s between tags, and in every gap crossing a black square of
the gap's width (Kalibr's "symmetry corners", which make each tag corner an X junction); a white
margin around the grid; a uniform grey beyond the board.

The orientation. A printed grid is read from the +z side of the target frame (x along the
columns, y along the rows, z towards the viewer: seen from the front the image of the target
plane is mirrored, x right and y up, say). On the target plane, the cell of tag i in row a (along
+y) and column b (along +x) is the cell (a, 9 − b) of OpenCV's marker image
``generateImageMarker(i, 10, borderBits=2)`` — the marker image with its columns reversed, so that
from the front it reads as that image. Its top-right cell (0, 9) lies at the tag's origin corner
(corner 0 of :meth:`CalibrationTarget.aprilgrid`), its top-left cell (0, 0) at corner 1 = (s, 0):
OpenCV's marker corners (top-left, top-right, bottom-right, bottom-left of the marker image) are
our corners 1, 0, 3, 2. That is what the real frame ``cam1_1403709395937837056.png`` of the shared
EuRoC data shows: decoded with OpenCV's tag36h11 (two border bits), the ids run along the grid as
``aprilgrid`` lays them out, and its 30 tags' corners, paired 1, 0, 3, 2, fit one target pose to
1.9 px RMS (OpenCV's unrefined corners); the other pairings (3, 2, 1, 0, a 180° turn of every
tag) fit to 31 px. Seen from behind (the camera on the −z side) the board is blank (its back).

Pixel (0, 0) is the centre of the top-left pixel (OpenCV's convention, and that of
:class:`torchspline.cameras.PinholeRadtan`); u runs along a row, v down the columns.
"""

from __future__ import annotations

import functools
from collections.abc import Callable

import numpy as np
import torch
from scipy import interpolate, ndimage

import torchspline as ts
from torchspline.targets import CalibrationTarget

# Grey levels of the texture: printed black and white are not 0 and 255, and the wall behind
# differs from both (so a board edge is an edge, but not a tag's).
BLACK, WHITE, BACKGROUND, BACK = 25.0, 225.0, 120.0, 170.0
MARGIN = 0.5  # the white margin around the grid's corner squares [tag sizes]

Pose = np.ndarray | Callable[[np.ndarray], np.ndarray]


def grid_geometry(target: CalibrationTarget) -> tuple[float, float]:
    """(tag side s [m], tag pitch s·(1 + tag_spacing) [m]) of an AprilGrid target."""
    if target.layout != "aprilgrid":
        raise ValueError(f"render draws AprilGrids, got a {target.layout}")
    points = target.points.double().numpy()
    side = float(points[1, 0] - points[0, 0])
    if target.cols > 1:
        pitch = float(points[4, 0] - points[0, 0])
    else:
        pitch = float(points[4, 1] - points[0, 1])
    return side, pitch


@functools.lru_cache(maxsize=4)
def _marker_cells(count: int) -> np.ndarray:
    """(count, 10, 10) float32 grey levels of tag36h11 ids 0..count−1 on the target plane: [tag,
    row along +y, column along +x] (OpenCV's marker images with their columns reversed: see the
    module docstring)."""
    import cv2

    dictionary = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_APRILTAG_36h11)
    markers = np.stack([cv2.aruco.generateImageMarker(dictionary, i, 10, borderBits=2) for i in range(count)])
    white = markers[:, :, ::-1] > 127
    return np.where(white, WHITE, BLACK).astype(np.float32)


def tag_bits(target: CalibrationTarget) -> np.ndarray:
    """(rows·cols, 10, 10) bool, True = white: each tag's cells on the target plane, indexed [tag,
    row along +y, column along +x] (cell (0, 0) at the tag's origin)."""
    return _marker_cells(target.rows * target.cols) == WHITE


def _texture_at(target: CalibrationTarget, x: np.ndarray, y: np.ndarray, corner_squares: bool) -> np.ndarray:
    """The grey level (float32, shape of x) of the grid's front at target-plane points (x, y) [m],
    from the layout (what :func:`texture` tabulates)."""
    side, pitch = grid_geometry(target)
    gap = pitch - side
    cells = _marker_cells(target.rows * target.cols)
    # Period j spans [j·pitch − gap, j·pitch + side): the gap before tag j, then tag j. Period
    # `cols` is only the gap (and corner squares) after the last tag.
    j = np.floor((x + gap) / pitch).astype(np.int64)
    i = np.floor((y + gap) / pitch).astype(np.int64)
    lx, ly = x - j * pitch, y - i * pitch  # in [−gap, side)
    in_x, in_y = lx >= 0, ly >= 0
    grid_x = (j >= 0) & ((j < target.cols) | ((j == target.cols) & ~in_x))
    grid_y = (i >= 0) & ((i < target.rows) | ((i == target.rows) & ~in_y))
    out = np.full(x.shape, BACKGROUND, np.float32)
    margin = MARGIN * side
    board = (x >= -gap - margin) & (x < target.cols * pitch + margin) & (y >= -gap - margin) & (y < target.rows * pitch + margin)
    out[board] = WHITE
    tag = grid_x & grid_y & in_x & in_y
    cell = side / 10
    b = np.clip((lx[tag] / cell).astype(np.int64), 0, 9)
    a = np.clip((ly[tag] / cell).astype(np.int64), 0, 9)
    out[tag] = cells[i[tag] * target.cols + j[tag], a, b]
    if corner_squares:
        out[grid_x & grid_y & ~in_x & ~in_y] = BLACK
    return out


@functools.lru_cache(maxsize=8)
def _texture_table(rows: int, cols: int, side: float, pitch: float, corner_squares: bool):
    """The texture as a table: the sorted edges (along x, along y) [m] where its grey level can
    change, and the level (len(edges_y) + 1, len(edges_x) + 1) float32 on each box between them
    (the outer boxes are the wall)."""
    target = CalibrationTarget.aprilgrid(rows, cols, side, pitch / side - 1)
    gap, margin, cell = pitch - side, MARGIN * side, side / 10

    def edges(count: int) -> np.ndarray:
        starts = np.arange(count)[:, None] * pitch
        inside = (starts + np.concatenate(([-gap], cell * np.arange(11)))).reshape(-1)  # each gap, then the tag's cells
        return np.unique(np.concatenate(([-gap - margin, count * pitch + margin, count * pitch], inside)))

    edges_x, edges_y = edges(cols), edges(rows)

    def middles(e: np.ndarray) -> np.ndarray:
        return np.concatenate(([e[0] - 1.0], 0.5 * (e[1:] + e[:-1]), [e[-1] + 1.0]))

    mx, my = np.meshgrid(middles(edges_x), middles(edges_y), indexing="xy")
    return edges_x, edges_y, _texture_at(target, mx, my, corner_squares)


def texture(target: CalibrationTarget, x: np.ndarray, y: np.ndarray, corner_squares: bool = True) -> np.ndarray:
    """The grey level (float32, shape of x) of the grid's front at target-plane points (x, y) [m]:
    a look-up in :func:`_texture_table` (the level is constant between its edges; a search for the
    box of each point is several times faster than the layout's arithmetic on millions of rays)."""
    side, pitch = grid_geometry(target)
    edges_x, edges_y, table = _texture_table(target.rows, target.cols, side, pitch, bool(corner_squares))
    return table[np.searchsorted(edges_y, y, side="right"), np.searchsorted(edges_x, x, side="right")]


def sample_offsets(supersample: int) -> np.ndarray:
    """(S², 2) the sub-pixel sample offsets (du, dv) [px] from a pixel's centre: one sample in each
    cell of an S × S split of the pixel, and no two samples in one row or one column of an S² × S²
    split (an "n-rooks" pattern). An edge along a row or a column then sees S² steps of coverage,
    not the S of a regular S × S grid: at S = 3 its position is quantized to 1/9 px instead of
    1/3 px. (On a frame like the real one, the detector's corner error per coordinate: 0.090 px
    with the regular grid, 0.062 px with this one, 0.051 px at S = 6 and 9, its own.)"""
    S = int(supersample)
    a, b = np.divmod(np.arange(S * S), S)  # the cell (row a, column b) of each sample
    return np.stack(((b * S + a + 0.5) / (S * S) - 0.5, (a * S + b + 0.5) / (S * S) - 0.5), -1)


@functools.lru_cache(maxsize=4)
def _rays(intrinsics: tuple[float, ...], width: int, height: int, supersample: int) -> tuple[np.ndarray, np.ndarray]:
    """The rays (S², height, width, 3) float32 in the camera frame (z = 1) through each pixel's
    samples (:func:`sample_offsets`), and the samples' rows v (S², height) float64 [px].

    :meth:`PinholeRadtan.unproject` runs on a grid of every fourth pixel (with a ring of 16 px
    around the image, so that the spline's ends stay outside it), and a bicubic spline carries its
    normalized rays to the samples: unprojecting each of the 3.2 million samples of a 752 × 480
    image at S = 3 takes seconds, and the undistortion is smooth on the scale of pixels (the rays
    reproject to within 2e-5 px of their samples, the float32 rounding)."""
    step, pad = 4.0, 16.0
    grid_u, grid_v = np.arange(-pad, width + pad, step), np.arange(-pad, height + pad, step)
    pixels = torch.from_numpy(np.stack(np.meshgrid(grid_u, grid_v, indexing="xy"), -1))
    rays = ts.cameras.PinholeRadtan().unproject(pixels, torch.tensor(intrinsics, dtype=torch.float64), iterations=10).numpy()
    normalized = rays[..., :2] / rays[..., 2:]
    splines = [interpolate.RectBivariateSpline(grid_v, grid_u, normalized[..., k], kx=3, ky=3) for k in range(2)]
    offsets = sample_offsets(supersample)
    out = np.ones((len(offsets), height, width, 3), np.float32)
    rows = np.arange(height) + offsets[:, 1:]  # (S², H)
    for n, (du, dv) in enumerate(offsets):
        for k in range(2):
            out[n, ..., k] = splines[k](np.arange(height) + dv, np.arange(width) + du)
    return out, rows


def _poses(pose_of_row: Pose, rows: np.ndarray) -> np.ndarray:
    """T_CT (len(rows), 4, 4) float64 of each row: one pose for all (a global shutter) or the
    callable's poses at the rows."""
    if callable(pose_of_row):
        poses = np.asarray(pose_of_row(np.asarray(rows, dtype=np.float64)), dtype=np.float64)
        if poses.shape != (len(rows), 4, 4):
            raise ValueError(f"pose_of_row must map rows (R,) to poses (R, 4, 4), got {poses.shape}")
        return poses
    pose = np.asarray(pose_of_row, dtype=np.float64)
    if pose.shape != (4, 4):
        raise ValueError(f"a global-shutter pose must be (4, 4), got {pose.shape}")
    return np.broadcast_to(pose, (len(rows), 4, 4))


def render(
    target: CalibrationTarget,
    pose_of_row: Pose,
    intrinsics,
    size: tuple[int, int] = (752, 480),
    blur_px: float = 0.5,
    noise: float = 2.0,
    supersample: int = 3,
    rng: np.random.Generator | None = None,
    *,
    corner_squares: bool = True,
) -> np.ndarray:
    """A uint8 image (H, W) of ``target`` (an AprilGrid; see the module docstring for its look).

    pose_of_row: T_CT (4, 4), the target in the camera (a global shutter), or a callable mapping
    rows v (R,) float64 [px] to T_CT (R, 4, 4): the pose while row v is exposed (a rolling
    shutter; it is called once with the rows of all sub-pixel samples). intrinsics: the
    pinhole-radtan (8,) [fx, fy, cx, cy, k1, k2, p1, p2]. size: (W, H) [px].

    Each pixel is the mean of supersample² rays (through :meth:`PinholeRadtan.unproject`), each
    the texture where it meets the plane z = 0 under its row's pose; then a Gaussian blur of σ =
    ``blur_px`` [px] (the optics) and Gaussian noise of σ = ``noise`` grey levels, from ``rng``
    (default: seed 0), rounded and clipped to 0..255.
    """
    width, height = (int(n) for n in size)
    rays, rows = _rays(tuple(float(k) for k in intrinsics), width, height, int(supersample))
    T_ct = _poses(pose_of_row, rows.reshape(-1)).reshape(*rows.shape, 4, 4)  # (S², H, 4, 4)
    R_tc = np.swapaxes(T_ct[..., :3, :3], -1, -2)  # rotation camera → target, per sample row
    origin = -(R_tc @ T_ct[..., :3, 3:])[..., 0]  # camera centre in the target frame (S², H, 3)
    R = R_tc.astype(np.float32)[:, :, None]  # (S², H, 1, 3, 3)
    rx, ry, rz = rays[..., 0], rays[..., 1], rays[..., 2]
    d = [R[..., k, 0] * rx + R[..., k, 1] * ry + R[..., k, 2] * rz for k in range(3)]  # rays in the target frame
    ox, oy, oz = (origin[..., k : k + 1].astype(np.float32) for k in range(3))
    with np.errstate(divide="ignore", invalid="ignore"):
        depth = -oz / d[2]  # distance along the ray to z = 0
    hit = np.isfinite(depth) & (depth > 0)
    depth = np.where(hit, depth, 0)
    x, y = ox + depth * d[0], oy + depth * d[1]
    value = np.full(rays.shape[:3], BACKGROUND, np.float32)
    front = hit & (oz > 0)  # the printed side faces +z: the camera must be on that side
    value[front] = texture(target, x[front], y[front], corner_squares)
    back = hit & (oz <= 0)
    if back.any():
        side, pitch = grid_geometry(target)
        gap, margin = pitch - side, MARGIN * side
        xb, yb = x[back], y[back]
        board = (
            (xb >= -gap - margin)
            & (xb < target.cols * pitch + margin)
            & (yb >= -gap - margin)
            & (yb < target.rows * pitch + margin)
        )
        value[back] = np.where(board, BACK, BACKGROUND)
    image = value.mean(0)
    if blur_px > 0:
        image = ndimage.gaussian_filter(image, blur_px, mode="nearest")
    rng = np.random.default_rng(0) if rng is None else rng
    if noise > 0:
        image = image + rng.normal(0.0, noise, image.shape)
    return np.clip(np.round(image), 0, 255).astype(np.uint8)


def true_corners(
    target: CalibrationTarget, pose_of_row: Pose, intrinsics, size: tuple[int, int] = (752, 480), iterations: int = 6
) -> np.ndarray:
    """(N, 2) float64 [px]: where the target's corners are in the image :func:`render` draws with
    the same pose; NaN for a corner behind the camera, on the board's unprinted side, or outside
    the image. With a rolling shutter, corner X is seen in row v under the pose of row v: v by
    fixed-point iteration (as ``train.camera_simulation.render``: each step moves v by d·|dv/dt|
    times the last one, a small fraction)."""
    width, height = (int(n) for n in size)
    points = target.points.double().numpy()
    model, K = ts.cameras.PinholeRadtan(), torch.as_tensor(np.asarray(intrinsics, dtype=np.float64))

    def project(rows: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        T = _poses(pose_of_row, rows)
        X_c = (T[:, :3, :3] @ points[:, :, None])[..., 0] + T[:, :3, 3]
        front = (-(np.swapaxes(T[:, :3, :3], 1, 2) @ T[:, :3, 3:])[:, 2, 0]) > 0
        return model.project(torch.from_numpy(X_c), K).numpy(), X_c[:, 2], front

    rows = np.full(len(points), (height - 1) / 2)
    for _ in range(iterations if callable(pose_of_row) else 1):
        pixels, depth, front = project(rows)
        rows = np.clip(np.nan_to_num(pixels[:, 1], nan=0.0), 0, height - 1)
    u, v = pixels[:, 0], pixels[:, 1]
    seen = (depth > 0.05) & front & (u >= 0) & (u <= width - 1) & (v >= 0) & (v <= height - 1)
    return np.where(seen[:, None], pixels, np.nan)
