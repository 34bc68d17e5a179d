"""Reprojection residuals of a (rolling-shutter) camera rigidly mounted on the spline's body.

A camera at T_BC in the body frame (rotation R_BC camera → body, its centre p_BC in the body)
observes a world point X_W at pixel z. With the body pose T_WB(t) = (R, p) from the spline:

    X_B = Rᵀ (X_W − p),   X_C = R_BCᵀ (X_B − p_BC),   r = π(X_C; intrinsics) − z      (2 px)

The image is read out row by row (a rolling shutter): an observation in row v of the frame
stamped t is taken at

    t_obs = t + τ + d · v

with τ the camera's time offset against the spline's clock and d the line delay (seconds per row;
d = 0 is a global shutter). v is the *observed* row, as in Kalibr, so the time of each row is known
before the prediction (no implicit equation in the solver).

Jacobians, with J_π = ∂π/∂X_C (2 × 3) from the camera model and d = X_W − p:

- knots: ∂X_B/∂δ = Rᵀ d^ J_R − Rᵀ J_p (J_R, J_p: the rotation rows and the position Jacobian of
  the value's left perturbation, from the spline's O(k) blocks), ∂r/∂δ = J_π R_BCᵀ ∂X_B/∂δ;
- time: dX_B/dt = −ω × X_B − Rᵀ ṗ (ω the body angular velocity), ∂r/∂τ = J_π R_BCᵀ dX_B/dt and
  ∂r/∂d = v · ∂r/∂τ;
- extrinsic: a left step R_BC ← Exp(h) R_BC gives ∂X_C/∂h = R_BCᵀ (X_B − p_BC)^; ∂X_C/∂p_BC = −R_BCᵀ;
- intrinsics: ∂π/∂intrinsics from the model; landmark X_W: J_π R_BCᵀ Rᵀ.

Landmarks are either known per observation (``points``: a calibration target's corners in the
world) or a parameter block (L, 3) stored flat (3L,), with ``landmark_index`` per observation; the
block's Jacobian is dense (M, 2, 3L), so a parameter block suits tens to a few hundred landmarks.
"""

from __future__ import annotations

import torch
from torch import Tensor

from ..cameras import INTRINSICS, CameraModel, camera_model
from ..lie import so3
from ..splines import SplineKind
from .residuals import Residual, _as_float_tensor, _left


class _Fixed:
    """Marks a calibration part given as a fixed tensor (not a parameter name)."""

    def __repr__(self) -> str:
        return "<fixed>"


_FIXED = _Fixed()


class ReprojectionResidual(Residual):
    """r = π(R_BCᵀ (Rᵀ (X_W − p) − p_BC)) − z, pixels (2), at t + τ + d·v (see the module docstring).

    Args:
        times: (M,) the stamp of each observation's frame (the start of its readout), camera clock.
        pixels: (M, 2) the observed (u, v); v is the row.
        points: (M, 3) the observed world points, if known (e.g. a calibration target's corners).
        landmarks: instead of ``points``, the name of a (3L,) parameter holding L world points, with
        landmark_index: (M,) which landmark each observation sees; num_landmarks: L (default:
            the largest index + 1).
        camera: a :class:`~torchspline.cameras.CameraModel` or its name ("pinhole-radtan", "equidistant").
        intrinsics: the name of an (8,) parameter, or a fixed (8,) tensor.
        rotation: R_BC, the name of a (3, 3) :class:`~.parameters.Rotation` parameter, a fixed (3, 3)
            tensor, or None (the identity).
        translation: p_BC, the name of a (3,) parameter, a fixed (3,) tensor, or None (zero).
        line_delay: the name of a (1,) parameter d [s per row], or None (a global shutter).
        time_offset, information, loss, name: as for every :class:`~.residuals.Residual`.

    Observations with a non-finite time, pixel, point or index are dropped (``num_dropped``). A
    point at or behind the pinhole (z ≤ 10⁻⁶ in the camera) has a NaN residual: the solver rejects
    steps that move a point there, and an initial estimate with such points is an error naming
    this block. Defined for the kinds of 3-D rigid motion (SE(3), SO(3)×R³).
    """

    dim, derivatives = 2, 0

    def __init__(
        self,
        times,
        pixels,
        points=None,
        *,
        landmarks: str | None = None,
        landmark_index=None,
        num_landmarks: int | None = None,
        camera: str | CameraModel = "pinhole-radtan",
        intrinsics: str | Tensor = "intrinsics",
        rotation: str | Tensor | None = None,
        translation: str | Tensor | None = None,
        line_delay: str | None = None,
        **kwargs,
    ) -> None:
        pixels = _as_float_tensor(pixels, "pixels", times)
        times = _as_float_tensor(times, "times", pixels)
        if pixels.ndim != 2 or pixels.shape[1] != 2:
            raise ValueError(f"pixels must have shape (M, 2), got {tuple(pixels.shape)}")
        if (points is None) == (landmarks is None):
            raise ValueError(
                "give either points (M, 3), the known world points, or landmarks (a parameter name) with landmark_index"
            )
        M = len(pixels)
        keep = torch.isfinite(pixels).all(1) & (torch.isfinite(times) if times.ndim == 1 else torch.ones(M, dtype=torch.bool))
        if points is not None:
            points = _as_float_tensor(points, "points", pixels)
            if points.shape != (M, 3):
                raise ValueError(f"points must have shape ({M}, 3) like the pixels, got {tuple(points.shape)}")
            keep &= torch.isfinite(points).all(1)
            index = None
        else:
            if not isinstance(landmarks, str):
                raise TypeError(f"landmarks must be a parameter name, got {type(landmarks).__name__}")
            if landmark_index is None:
                raise ValueError("landmarks need landmark_index (M,): the landmark of each observation")
            index = torch.as_tensor(landmark_index)
            if index.shape != (M,) or index.is_floating_point() or index.dtype == torch.bool:
                raise ValueError(f"landmark_index must be (M,) = ({M},) integers, got {index.dtype} {tuple(index.shape)}")
            if M and int(index.min()) < 0:
                raise ValueError(f"landmark_index has negative entries (min {int(index.min())})")
            L = int(index.max()) + 1 if M else 0
            num_landmarks = L if num_landmarks is None else int(num_landmarks)
            if num_landmarks < L:
                raise ValueError(f"landmark_index reaches {L - 1}, beyond num_landmarks = {num_landmarks}")
            index = index.to(torch.long)
        if intrinsics is None:
            raise TypeError("intrinsics must be a parameter name or a fixed (8,) tensor, got None")
        self.model = camera_model(camera)
        self._fixed: dict[str, Tensor] = {}
        for what, value, shape in (
            ("intrinsics", intrinsics, (INTRINSICS,)),
            ("rotation", rotation, (3, 3)),
            ("translation", translation, (3,)),
        ):
            if value is None or isinstance(value, str):
                continue
            value = _as_float_tensor(value, what, pixels)
            if tuple(value.shape) != shape or not bool(torch.isfinite(value).all()):
                raise ValueError(f"a fixed {what} must be a finite tensor of shape {shape}, got {tuple(value.shape)}")
            if what == "rotation":
                error = float((value.T @ value - torch.eye(3, dtype=value.dtype, device=value.device)).abs().max())
                if error > 1e-6 or float(torch.linalg.det(value)) < 0:
                    raise ValueError(f"a fixed rotation must be a rotation matrix (RᵀR − I off by {error:.1e})")
            self._fixed[what] = value
        if line_delay is not None and not isinstance(line_delay, str):
            raise TypeError(f"line_delay must be a parameter name or None, got {type(line_delay).__name__}")
        # Drop here (points, indices, pixels and per-observation weights together); the base class
        # then sees finite rows only.
        information = kwargs.get("information")
        if isinstance(information, Tensor) and information.ndim == 3 and information.shape[0] == M:
            kwargs["information"] = information[keep]
        super().__init__(times[keep], pixels[keep], **kwargs)
        self.num_dropped += int((~keep).sum())
        self.points = None if points is None else points[keep]
        self.landmark_index = None if index is None else index[keep]
        self.landmarks = landmarks
        self.num_landmarks: int = int(num_landmarks) if landmarks and num_landmarks is not None else 0
        self.intrinsics: str | _Fixed = intrinsics if isinstance(intrinsics, str) else _FIXED
        self.rotation: str | _Fixed | None = rotation if isinstance(rotation, str) or rotation is None else _FIXED
        self.translation: str | _Fixed | None = translation if isinstance(translation, str) or translation is None else _FIXED
        self.line_delay = line_delay

    # ---- parameters ---------------------------------------------------------------------------
    def _named(self) -> dict[str, tuple[int, ...]]:
        shapes: dict[str, tuple[int, ...]] = {}
        for name, shape in (
            (self.intrinsics, (INTRINSICS,)),
            (self.rotation, (3, 3)),
            (self.translation, (3,)),
            (self.line_delay, (1,)),
        ):
            if isinstance(name, str):
                shapes[name] = shape
        if self.landmarks:
            shapes[self.landmarks] = (3 * self.num_landmarks,)
        return shapes

    def parameter_names(self):
        return super().parameter_names() + list(self._named())

    def parameter_shapes(self):
        return {**super().parameter_shapes(), **self._named()}

    def _value(self, what: str, params, like: Tensor) -> Tensor | None:
        name = getattr(self, what)
        if name is None:
            return None
        value = self._fixed[what] if name is _FIXED else params[name]
        return value.to(like.dtype)

    @classmethod
    def supports(cls, kind: SplineKind) -> bool:
        return kind.supports_accelerometer  # the kinds of 3-D rigid motion

    def rows(self, index: slice) -> ReprojectionResidual:
        part = super().rows(index)
        assert isinstance(part, ReprojectionResidual)
        part.points = None if self.points is None else self.points[index]
        part.landmark_index = None if self.landmark_index is None else self.landmark_index[index]
        return part

    # ---- time ---------------------------------------------------------------------------------
    def _time_shift(self, params):
        shift = super()._time_shift(params)
        if self.line_delay:
            rows = params[self.line_delay] * self.measured[:, 1].to(params[self.line_delay].dtype)
            shift = rows if shift is None else shift + rows
        return shift

    def _has_time_parameters(self) -> bool:
        return bool(self.time_offset or self.line_delay)

    # ---- prediction and Jacobians -------------------------------------------------------------
    def world_points(self, params, like: Tensor) -> Tensor:
        """X_W (M, 3) of each observation."""
        if self.points is not None:
            return self.points.to(like.dtype)
        return params[self.landmarks].to(like.dtype).reshape(-1, 3)[self.landmark_index]

    def _geometry(self, out, kind, params):
        """R (M,3,3), X_B (M,3), X_B − p_BC (M,3), R_BCᵀ (3,3) or None, X_C (M,3)."""
        R, p = kind.rotation(out.value), kind.position(out.value)
        X_B = (R.transpose(-1, -2) @ (self.world_points(params, p) - p).unsqueeze(-1)).squeeze(-1)
        t_bc = self._value("translation", params, p)
        rel = X_B if t_bc is None else X_B - t_bc
        R_bc = self._value("rotation", params, p)
        Rt_bc = None if R_bc is None else R_bc.transpose(0, 1)
        X_C = rel if Rt_bc is None else rel @ Rt_bc.transpose(0, 1)
        return R, X_B, rel, Rt_bc, X_C

    def camera_points(self, out, kind, params) -> Tensor:
        """X_C (M, 3): the observed points in the camera frame at the observation times."""
        return self._geometry(out, kind, params)[-1]

    def predict(self, out, kind, params):
        X_C = self.camera_points(out, kind, params)
        return self.model.project(X_C, self._value("intrinsics", params, X_C)) - self.measured.to(X_C.dtype)

    _memo: dict | None = None  # the projection of the linearization in progress

    def linearize(self, spline, params):
        # The knot, time and parameter Jacobians all need the projection at the same outputs:
        # computed once per linearization.
        self._memo = {}
        try:
            return super().linearize(spline, params)
        finally:
            self._memo = None

    def _projection(self, out, kind, params):
        memo = self._memo
        if memo is not None and memo.get("out") is out:
            return memo["value"]
        value = self._project_with_jacobians(out, kind, params)
        if memo is not None:
            memo.update(out=out, value=value)
        return value

    def _project_with_jacobians(self, out, kind, params):
        R, X_B, rel, Rt_bc, X_C = self._geometry(out, kind, params)
        _, J_point, J_int = self.model.project(X_C, self._value("intrinsics", params, X_C), jacobians=True)
        # ∂r/∂X_B = J_π R_BCᵀ
        J_body = J_point if Rt_bc is None else J_point @ Rt_bc
        return R, X_B, rel, Rt_bc, J_point, J_body, J_int

    def _knot_jacobian(self, out, blocks, kind, params, r):
        R, X_B, _, _, _, J_body, _ = self._projection(out, kind, params)
        Rt = R.transpose(-1, -2)
        d = (R @ X_B.unsqueeze(-1)).squeeze(-1)  # X_W − p
        J_R = kind.angular_rows(blocks.value)  # (M, k, 3, D)
        J_p = kind.position_jacobian(out.value, blocks.value)  # (M, k, 3, D)
        dXB = _left(Rt @ so3.hat(d), J_R) - _left(Rt, J_p)
        return _left(J_body, dXB)

    def _time_derivative(self, out, kind, params, r):
        memo = self._memo
        if memo is not None and memo.get("rate_out") is out:
            return memo["rate"]
        rate = self._pixel_rate(out, kind, params)
        if memo is not None:
            memo.update(rate_out=out, rate=rate)
        return rate

    def _pixel_rate(self, out, kind, params):
        """dr/dt (M, 2): the pixels' motion at the observation times."""
        R, X_B, _, _, _, J_body, _ = self._projection(out, kind, params)
        w = kind.angular(out.velocity)
        v_world = kind.position_rate(out.value, out.velocity)
        dXB = -so3.cross(w, X_B) - (R.transpose(-1, -2) @ v_world.unsqueeze(-1)).squeeze(-1)
        return (J_body @ dXB.unsqueeze(-1)).squeeze(-1)

    def _parameter_jacobians(self, out, kind, params, r):
        R, _, rel, Rt_bc, J_point, J_body, J_int = self._projection(out, kind, params)
        jac = {}
        if isinstance(self.intrinsics, str):
            jac[self.intrinsics] = J_int
        if isinstance(self.rotation, str):
            jac[self.rotation] = J_point @ (Rt_bc @ so3.hat(rel))
        if isinstance(self.translation, str):
            jac[self.translation] = -J_body
        if self.landmarks:
            J = J_body @ R.transpose(-1, -2)  # (M, 2, 3)
            full = J.new_zeros(len(J), 2, self.num_landmarks, 3)
            full[torch.arange(len(J), device=J.device), :, self.landmark_index] = J
            jac[self.landmarks] = full.reshape(len(J), 2, 3 * self.num_landmarks)
        if self.line_delay:
            rate = self._time_derivative(out, kind, params, r)
            jac[self.line_delay] = (rate * self.measured[:, 1:2].to(rate.dtype)).unsqueeze(-1)
        return jac
