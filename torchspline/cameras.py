"""Camera projection models with analytic Jacobians, batched: pinhole with radial-tangential
distortion, and the equidistant (fisheye) model.

Both take points in the camera frame (x right, y down, z forward: the optical axis) and 8
intrinsics, and give pixels (u, v) with v the image row:

=====================  ============================================  ================================================
model                  intrinsics (8,)                               projection of X = (x, y, z), a = x/z, b = y/z
=====================  ============================================  ================================================
:class:`PinholeRadtan` fx, fy, cx, cy, k1, k2, p1, p2                r² = a² + b², ρ = 1 + k1 r² + k2 r⁴,
                                                                     a' = ρ a + 2 p1 a b + p2 (r² + 2a²),
                                                                     b' = ρ b + p1 (r² + 2b²) + 2 p2 a b
:class:`Equidistant`   fx, fy, cx, cy, k1, k2, k3, k4                θ = atan2(√(x² + y²), z),
                                                                     θ_d = θ (1 + k1 θ² + k2 θ⁴ + k3 θ⁶ + k4 θ⁸),
                                                                     (a', b') = θ_d (x, y) / √(x² + y²)
=====================  ============================================  ================================================

and u = fx a' + cx, v = fy b' + cy. These are the "pinhole-radtan" and "pinhole-equi" models of
Kalibr and, for points in front of the camera, OpenCV's ``cv2.projectPoints`` /
``cv2.fisheye.projectPoints`` (J. Kannala and S. Brandt, *A generic camera model and calibration
method for conventional, wide-angle, and fish-eye lenses*, IEEE PAMI 2006). The equidistant model
stays defined beyond 90° off the axis (θ from atan2, where OpenCV's atan(r) folds the rear
hemisphere onto the front), up to the direction straight behind the camera.

:meth:`CameraModel.project` with ``jacobians=True`` also returns ∂(u, v)/∂X (…, 2, 3) and
∂(u, v)/∂intrinsics (…, 2, 8); :meth:`CameraModel.unproject` inverts the distortion by Newton's
method and returns unit rays.
"""

from __future__ import annotations

import torch
from torch import Tensor

INTRINSICS = 8
MIN_DEPTH = 1e-6  # z below this (a point at or behind the pinhole) is "not in front of the camera"


def _check(points: Tensor, intrinsics: Tensor, what: str) -> tuple[Tensor, Tensor]:
    if not isinstance(points, Tensor) or points.shape[-1:] != (3,):
        raise ValueError(f"{what}: points must be a tensor (..., 3), got {getattr(points, 'shape', type(points))}")
    if not isinstance(intrinsics, Tensor) or intrinsics.shape[-1:] != (INTRINSICS,):
        raise ValueError(f"{what}: intrinsics must be a tensor (..., 8), got {getattr(intrinsics, 'shape', type(intrinsics))}")
    return points, intrinsics.to(points.dtype)


class CameraModel:
    """A projection X (camera frame) → pixel, with its Jacobians; see the module docstring."""

    name: str
    intrinsic_names: tuple[str, ...]

    def project(self, points: Tensor, intrinsics: Tensor, jacobians: bool = False):
        """Pixels (..., 2) of points (..., 3) with intrinsics (8,) or (..., 8); with
        ``jacobians=True`` the tuple (pixels, ∂uv/∂X (..., 2, 3), ∂uv/∂intrinsics (..., 2, 8)).

        Points with z ≤ MIN_DEPTH are not in front of the camera: their pixels are NaN (for the
        pinhole model; the equidistant model projects every direction but the optical axis behind)."""
        points, intrinsics = _check(points, intrinsics, f"{self.name}.project")
        f, c = intrinsics[..., 0:2], intrinsics[..., 2:4]
        distorted, d_point, d_coeffs = self._distort(points, intrinsics[..., 4:8])
        pixels = f * distorted + c
        if not jacobians:
            return pixels
        d_point = f.unsqueeze(-1) * d_point
        shape = pixels.shape[:-1]
        J_int = pixels.new_zeros(*shape, 2, INTRINSICS)
        J_int[..., 0, 0] = distorted[..., 0]
        J_int[..., 1, 1] = distorted[..., 1]
        J_int[..., 0, 2] = 1.0
        J_int[..., 1, 3] = 1.0
        J_int[..., :, 4:] = f.unsqueeze(-1) * d_coeffs
        return pixels, d_point, J_int

    def _distort(self, points: Tensor, coeffs: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """(a', b') (..., 2), ∂(a', b')/∂X (..., 2, 3) and ∂(a', b')/∂coeffs (..., 2, 4)."""
        raise NotImplementedError

    def unproject(self, pixels: Tensor, intrinsics: Tensor, iterations: int = 20) -> Tensor:
        """Unit rays (..., 3) in the camera frame of pixels (..., 2): the distortion inverted by
        Newton's method (``iterations`` steps; converged to machine precision well inside the
        image for the distortion of real lenses)."""
        if not isinstance(pixels, Tensor) or pixels.shape[-1:] != (2,):
            raise ValueError(f"{self.name}.unproject: pixels must be a tensor (..., 2)")
        intrinsics = intrinsics.to(pixels.dtype)
        distorted = (pixels - intrinsics[..., 2:4]) / intrinsics[..., 0:2]
        return self._undistort(distorted, intrinsics[..., 4:8], iterations)

    def _undistort(self, distorted: Tensor, coeffs: Tensor, iterations: int) -> Tensor:
        raise NotImplementedError

    def __repr__(self) -> str:
        return f"{type(self).__name__}()"


class PinholeRadtan(CameraModel):
    """Pinhole with radial (k1, k2) and tangential (p1, p2) distortion; intrinsics
    [fx, fy, cx, cy, k1, k2, p1, p2]."""

    name = "pinhole-radtan"
    intrinsic_names = ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2")

    @staticmethod
    def _normalized_distortion(a: Tensor, b: Tensor, coeffs: Tensor):
        k1, k2, p1, p2 = (coeffs[..., i] for i in range(4))
        r2 = a * a + b * b
        radial = 1 + k1 * r2 + k2 * r2 * r2
        ad = radial * a + 2 * p1 * a * b + p2 * (r2 + 2 * a * a)
        bd = radial * b + p1 * (r2 + 2 * b * b) + 2 * p2 * a * b
        # ∂(a', b')/∂(a, b)
        g = 2 * (k1 + 2 * k2 * r2)  # d radial / d(r²) · 2
        daa = radial + g * a * a + 2 * p1 * b + 6 * p2 * a
        dab = g * a * b + 2 * p1 * a + 2 * p2 * b
        dbb = radial + g * b * b + 6 * p1 * b + 2 * p2 * a
        return ad, bd, (daa, dab, dab, dbb), r2

    def _distort(self, points, coeffs):
        z = points[..., 2]
        inv_z = torch.where(z > MIN_DEPTH, 1 / z, torch.full_like(z, float("nan")))
        a, b = points[..., 0] * inv_z, points[..., 1] * inv_z
        ad, bd, (daa, dab, dba, dbb), r2 = self._normalized_distortion(a, b, coeffs)
        distorted = torch.stack((ad, bd), -1)
        # ∂(a, b)/∂X = [[1/z, 0, −a/z], [0, 1/z, −b/z]]
        zero = torch.zeros_like(a)
        dn = torch.stack((torch.stack((inv_z, zero, -a * inv_z), -1), torch.stack((zero, inv_z, -b * inv_z), -1)), -2)
        dd = torch.stack((torch.stack((daa, dab), -1), torch.stack((dba, dbb), -1)), -2)
        d_coeffs = torch.stack(
            (
                torch.stack((a * r2, a * r2 * r2, 2 * a * b, r2 + 2 * a * a), -1),
                torch.stack((b * r2, b * r2 * r2, r2 + 2 * b * b, 2 * a * b), -1),
            ),
            -2,
        )
        return distorted, dd @ dn, d_coeffs

    def _undistort(self, distorted, coeffs, iterations):
        a, b = distorted[..., 0].clone(), distorted[..., 1].clone()
        for _ in range(iterations):
            ad, bd, (daa, dab, dba, dbb), _ = self._normalized_distortion(a, b, coeffs)
            ea, eb = ad - distorted[..., 0], bd - distorted[..., 1]
            det = daa * dbb - dab * dba
            a = a - (dbb * ea - dab * eb) / det
            b = b - (daa * eb - dba * ea) / det
        ray = torch.stack((a, b, torch.ones_like(a)), -1)
        return ray / ray.norm(dim=-1, keepdim=True)


class Equidistant(CameraModel):
    """The equidistant fisheye model (Kannala–Brandt with 4 coefficients); intrinsics
    [fx, fy, cx, cy, k1, k2, k3, k4]."""

    name = "equidistant"
    intrinsic_names = ("fx", "fy", "cx", "cy", "k1", "k2", "k3", "k4")
    _SMALL = 1e-8  # ρ/|z| below this: the series at the optical axis

    @staticmethod
    def _theta_d(theta: Tensor, coeffs: Tensor) -> tuple[Tensor, Tensor]:
        """θ_d(θ) and dθ_d/dθ."""
        t2 = theta * theta
        k1, k2, k3, k4 = (coeffs[..., i] for i in range(4))
        poly = 1 + t2 * (k1 + t2 * (k2 + t2 * (k3 + t2 * k4)))
        dpoly = 1 + t2 * (3 * k1 + t2 * (5 * k2 + t2 * (7 * k3 + t2 * 9 * k4)))
        return theta * poly, dpoly

    def _distort(self, points, coeffs):
        x, y, z = points[..., 0], points[..., 1], points[..., 2]
        rho2 = x * x + y * y
        rho = rho2.sqrt()
        theta = torch.atan2(rho, z)
        td, dtd = self._theta_d(theta, coeffs)
        small = (rho <= self._SMALL * z.abs()) & (z > 0)
        safe_rho = torch.where(small, torch.ones_like(rho), rho)
        # s = θ_d / ρ and its derivatives; at the axis (ρ → 0, z > 0) the series
        # s = 1/z + (k1 − 1/3) ρ²/z³ + …, (∂s/∂ρ)/ρ → 2 (k1 − 1/3)/z³, ∂s/∂z → −1/z².
        k1 = coeffs[..., 0]
        s = torch.where(small, 1 / z, td / safe_rho)
        q = rho2 + z * z
        ds_drho_over_rho = torch.where(
            small, 2 * (k1 - 1 / 3) / z**3, (dtd * z / q / safe_rho - td / (safe_rho * safe_rho)) / safe_rho
        )
        ds_dz = torch.where(small, -1 / (z * z), -dtd / q)  # dθ/dz = −ρ/q, so ∂s/∂z = θ_d'·(−ρ/q)/ρ
        distorted = torch.stack((s * x, s * y), -1)
        dx = torch.stack((s + x * x * ds_drho_over_rho, x * y * ds_drho_over_rho, x * ds_dz), -1)
        dy = torch.stack((x * y * ds_drho_over_rho, s + y * y * ds_drho_over_rho, y * ds_dz), -1)
        # ∂(a', b')/∂k_i = θ^(2i+1) (x, y)/ρ, with θ/ρ → 1/z at the axis.
        theta_over_rho = torch.where(small, 1 / z, theta / safe_rho)
        powers = torch.stack([theta ** (2 * i) for i in range(1, 5)], -1) * theta_over_rho.unsqueeze(-1)
        d_coeffs = torch.stack((x.unsqueeze(-1) * powers, y.unsqueeze(-1) * powers), -2)
        return distorted, torch.stack((dx, dy), -2), d_coeffs

    def _undistort(self, distorted, coeffs, iterations):
        target = distorted.norm(dim=-1)
        theta = target.clone()
        for _ in range(iterations):
            td, dtd = self._theta_d(theta, coeffs)
            theta = theta - (td - target) / dtd
        safe = torch.where(target > 0, target, torch.ones_like(target))
        direction = distorted / safe.unsqueeze(-1)
        ray = torch.cat((theta.sin().unsqueeze(-1) * direction, theta.cos().unsqueeze(-1)), -1)
        return torch.where((target > 0).unsqueeze(-1), ray, torch.tensor([0.0, 0.0, 1.0], dtype=ray.dtype).expand_as(ray))


# "pinhole-equi" is Kalibr's name of the equidistant model.
MODELS: dict[str, CameraModel] = {"pinhole-radtan": PinholeRadtan(), "equidistant": Equidistant(), "pinhole-equi": Equidistant()}


def camera_model(name: str | CameraModel) -> CameraModel:
    """The model called ``name`` ("pinhole-radtan", "equidistant" alias "pinhole-equi"), or ``name`` itself if it is one."""
    if isinstance(name, CameraModel):
        return name
    if name not in MODELS:
        raise ValueError(f"unknown camera model {name!r}: one of {sorted(MODELS)}")
    return MODELS[name]
