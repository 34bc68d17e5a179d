"""Measurement residuals on a spline trajectory, batched over measurements, with analytic Jacobians.

Every residual type maps the spline's outputs at the measurement times (value, velocity,
acceleration — :class:`~torchspline.SplineEvaluation`) and the extra parameters it names (biases,
gravity, a time offset) to a residual r (M, m). Its Jacobians are assembled from the spline's O(k)
Jacobian blocks (:meth:`~torchspline.UniformSpline.jacobians`) w.r.t. the k knots active at each
measurement, so a residual never touches more than k consecutive knots: the normal equations stay
block-banded (see :mod:`.normal_equations`).

Conventions (DESIGN.md): knots are perturbed on the left, X ← Exp(δ) X; the knot tangent is D = 3
(SO3), 6 [v, ω] (SE3), 6 [translation, rotation] (SO3xR3), d (Rd). For the spline value the
Jacobian blocks J0 are those of the left error ε = Log(X' X⁻¹), so for an orientation or pose
residual r = Log(X(t) X̃⁻¹):

    r(δ) = Log(Exp(ε) Exp(r)) ≈ r + J_l⁻¹(r) ε   ⇒   ∂r/∂δ = J_l⁻¹(r) J0.

The J_l⁻¹(r) factor matters away from r = 0: the reference C++ code (basalt) uses J_l(r) there,
which is only right to first order in r (tests check both at residuals of 0.3–2 rad).

IMU residuals (paper 000 eq. 69–70; Geneva eq. 24–27), with R(t) body → world:

    gyroscope      r_ω = ω(t) − ω̃ + b_g                       ω: body angular velocity
    accelerometer  r_a = R(t)ᵀ (p̈(t) + g) − ã + b_a            g: gravity "up" (≈ +9.81 e_z in ENU)

For SO(3)×R³ p̈ is the second derivative of the position spline. For the coupled SE(3) spline it
is the translational part of T̈ (paper eq. 40): with the body twist ξ = [v, ω], ṗ = R v and
p̈ = R (ω × v + v̇), so R(t)ᵀ p̈ = ω × v + v̇.

Time offsets: a residual may name a scalar parameter τ (shape (1,)); a measurement stamped t is
then compared with the trajectory at t + τ, and ∂r/∂τ = dr/dt uses one more time derivative of the
spline (for the accelerometer, the jerk).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from .. import _validation as V
from ..lie import se3, so3
from ..splines import RdSpline, SE3Spline, SO3Spline, SO3xR3Spline, SplineEvaluation, UniformSpline
from .robust import RobustLoss, TrivialLoss

KINDS = {RdSpline: "rd", SO3Spline: "so3", SE3Spline: "se3", SO3xR3Spline: "so3xr3"}


class TimeOutOfRange(ValueError):
    """A measurement time (shifted by its time offset) fell outside the spline's valid range."""


def spline_kind(spline: UniformSpline) -> str:
    """'rd', 'so3', 'se3' or 'so3xr3'."""
    for cls, name in KINDS.items():
        if isinstance(spline, cls):
            return name
    raise TypeError(f"unsupported spline type {type(spline).__name__}")


# ---- reading the parts of spline outputs, per kind ---------------------------------------------
def _rotation(value: Tensor, kind: str) -> Tensor:
    return value if kind == "so3" else value[..., :3, :3]


def _position(value: Tensor, kind: str) -> Tensor:
    return value if kind == "rd" else value[..., :3, 3]


def _angular(x: Tensor, kind: str) -> Tensor:
    """ω-part of a velocity-like vector (M, D) or rows of a Jacobian block (M, k, D, ·)."""
    return x if kind == "so3" else x[..., 3:6]


def _linear(x: Tensor, kind: str) -> Tensor:
    return x if kind == "rd" else x[..., :3]


def _angular_rows(J: Tensor, kind: str) -> Tensor:
    return J if kind == "so3" else J[..., 3:6, :]


def _linear_rows(J: Tensor, kind: str) -> Tensor:
    return J if kind == "rd" else J[..., :3, :]


def _apply(A: Tensor, x: Tensor) -> Tensor:
    """A x for (..., m, n) and (..., n)."""
    return (A @ x.unsqueeze(-1)).squeeze(-1)


def _identity(r: Tensor) -> Tensor:
    """∂r/∂b = I (M, m, m) for an additive bias b."""
    return torch.eye(r.shape[-1], dtype=r.dtype, device=r.device).expand(len(r), -1, -1)


def _left(A: Tensor, J: Tensor) -> Tensor:
    """A (M, m, n) applied to every knot block J (M, k, n, D)."""
    return A.unsqueeze(-3) @ J


def _as_float_tensor(x, name: str, other=None) -> Tensor:
    """x as a tensor; non-tensors (lists, floats) become float64, or ``other``'s dtype when that is a
    float32/float64 tensor (never torch's float32 default)."""
    if x is None:
        raise TypeError(f"{name} must be a tensor, got None")
    if isinstance(x, Tensor):
        return x
    dtype = other.dtype if isinstance(other, Tensor) and other.dtype in V.SUPPORTED_DTYPES else torch.float64
    device = other.device if isinstance(other, Tensor) and other.device.type != "meta" else None
    try:
        return torch.as_tensor(x, dtype=dtype, device=device)
    except (TypeError, ValueError, RuntimeError) as e:
        raise TypeError(f"{name} must be a tensor or a nested list of numbers, got {type(x).__name__}: {e}") from None


def _check_data_tensor(x: Tensor, name: str) -> None:
    """x must be float32/float64 and not on the meta device."""
    V.reject_meta(x, name)
    if not x.is_floating_point():
        raise TypeError(f"{name} must be a floating-point tensor, got {x.dtype}")
    if x.dtype not in V.SUPPORTED_DTYPES:
        raise TypeError(f"{name} must be float32 or float64, got {x.dtype}")


@dataclass
class Linearization:
    """One residual block at the current estimate.

    residual: (M, m). start_index: (M,) first active knot. knot_jacobian: (M, k, m, D), block j
    w.r.t. knot start_index + j. parameter_jacobians: name → (M, m, E) for the extra parameters.
    information: (M, m, m) or (1, m, m), the weight W (robust weights not applied).
    """

    residual: Tensor
    start_index: Tensor
    knot_jacobian: Tensor
    parameter_jacobians: dict[str, Tensor]
    information: Tensor


class Residual:
    """Base class of a batch of M measurements of one type.

    Args:
        times: (M,) measurement times (seconds, the spline's clock unless ``time_offset`` is set).
        measured: (M, …) the measurements (shape per type).
        information: the weight W of each residual: None (identity), a float (σ⁻² · I), (m,) the
            diagonal, (m, m) shared, or (M, m, m) per measurement.
        loss: a :class:`~.robust.RobustLoss` (default: plain least squares).
        time_offset: name of a (1,) parameter τ: measurement t is compared with the spline at t + τ.
        name: a label for logs (default: the class name).

    Rows whose time or measurement is not finite (sensor dropouts) are dropped, not used;
    ``num_dropped`` says how many.
    """

    dim: int  # m
    derivatives: int  # the highest spline time derivative the prediction uses
    kinds: tuple[str, ...]  # the spline kinds this residual is defined for

    def __init__(
        self, times: Tensor, measured: Tensor, *, information=None, loss: RobustLoss | None = None,
        time_offset: str | None = None, name: str | None = None,
    ) -> None:
        times = _as_float_tensor(times, "times", measured)
        measured = _as_float_tensor(measured, "measured", times)
        _check_data_tensor(times, "times")
        _check_data_tensor(measured, "measured")
        if times.device != measured.device:
            raise ValueError(f"times (on {times.device}) and measured (on {measured.device}) must be on the same device")
        if times.ndim != 1:
            raise ValueError(f"times must have shape (M,), got {tuple(times.shape)}")
        measured = self._standardize(measured)
        if measured.shape[0] != times.shape[0]:
            raise ValueError(f"{len(times)} times but {measured.shape[0]} measurements")
        keep = torch.isfinite(times) & torch.isfinite(measured.flatten(1)).all(1)
        self.num_dropped = int((~keep).sum())
        self.times, self.measured = times[keep], measured[keep]
        self.information = self._information(information, keep)
        self.loss = loss if loss is not None else TrivialLoss()
        if not isinstance(self.loss, RobustLoss):
            raise TypeError(f"loss must be a RobustLoss, got {type(self.loss).__name__}")
        self.time_offset = time_offset
        self.name = name or type(self).__name__

    # ---- per type -------------------------------------------------------------------------------
    def _standardize(self, measured: Tensor) -> Tensor:
        """Check the measurement shape (M, …) and convert to the stored form."""
        if measured.ndim != 2 or measured.shape[1] != self.dim:
            expected = f"(M, {self.dim})" if self.dim > 0 else "(M, m)"
            raise ValueError(f"{type(self).__name__} measurements must have shape {expected}, got {tuple(measured.shape)}")
        return measured

    def predict(self, out: SplineEvaluation, kind: str, params: dict[str, Tensor]) -> Tensor:
        """The residuals (M, m) from the spline outputs at the (shifted) measurement times."""
        raise NotImplementedError

    def _knot_jacobian(self, out, blocks, kind, params, r) -> Tensor:
        """∂r/∂δ blocks (M, k, m, D) from the spline's Jacobian blocks (value, velocity, acceleration)."""
        raise NotImplementedError

    def _parameter_jacobians(self, out, kind, params, r) -> dict[str, Tensor]:
        """∂r/∂(named parameters), each (M, m, E); the time offset is handled by the base class."""
        return {}

    def _time_derivative(self, out, kind, params, r) -> Tensor:
        """dr/dt (M, m); ``out`` has one more derivative than :attr:`derivatives`."""
        raise NotImplementedError

    def parameter_names(self) -> list[str]:
        """Names of the extra parameters this residual uses (biases, gravity, time offset)."""
        return [self.time_offset] if self.time_offset else []

    def parameter_shapes(self) -> dict[str, tuple[int, ...]]:
        """The shape each named parameter must have: (1,) for the time offset τ, (3,) biases/gravity."""
        return {self.time_offset: (1,)} if self.time_offset else {}

    def _check_spline(self, spline: UniformSpline, kind: str) -> None:
        """Per-type checks of the measurements against the spline (e.g. its dimension)."""

    def check(self, spline: UniformSpline, params: dict[str, Tensor]) -> str:
        """Check the spline (kind, device) and the parameters this residual uses (present, tensors of
        the declared shape, finite, on the spline's device); returns the spline kind.

        Raises TypeError / ValueError, and KeyError for a name missing from ``params``.
        """
        kind = spline_kind(spline)
        self._check_kind(kind)
        if spline.device.type == "meta":
            raise ValueError(f"{self.name}: the spline is on the meta device")
        if self.times.device != spline.device:
            raise ValueError(f"{self.name}: the measurements (on {self.times.device}) must be on the spline's device ({spline.device})")
        self._check_spline(spline, kind)
        if not isinstance(params, dict):
            raise TypeError(f"params must be a dict name → tensor, got {type(params).__name__}")
        for name, shape in self.parameter_shapes().items():
            if name not in params:
                raise KeyError(f"{self.name} uses parameter {name!r}, which is not in params (names: {sorted(map(str, params))})")
            value = params[name]
            what = f"{self.name}: parameter {name!r}"
            if not isinstance(value, Tensor):
                raise TypeError(f"{what} must be a tensor of shape {shape}, got {type(value).__name__}")
            _check_data_tensor(value, what)
            if value.device != spline.device:
                raise ValueError(f"{what} (on {value.device}) must be on the spline's device ({spline.device})")
            if tuple(value.shape) != shape:
                raise ValueError(f"{what} must have shape {shape}, got {tuple(value.shape)}")
            if not bool(torch.isfinite(value.detach()).all()):
                raise ValueError(f"{what} contains non-finite values")
        return kind

    # ---- shared ---------------------------------------------------------------------------------
    def _information(self, information, keep: Tensor) -> Tensor:
        m = self.dim
        dtype, device = self.measured.dtype, self.measured.device
        if information is None:
            W = torch.eye(m, dtype=dtype, device=device)
        elif isinstance(information, (int, float)):
            W = float(information) * torch.eye(m, dtype=dtype, device=device)
        else:
            V.reject_meta(information, "information")
            if isinstance(information, Tensor) and information.device != device:
                raise ValueError(f"information (on {information.device}) must be on the measurements' device ({device})")
            try:
                W = torch.as_tensor(information, dtype=dtype, device=device)
            except (TypeError, ValueError, RuntimeError) as e:
                raise TypeError(f"information must be a float or a tensor, got {type(information).__name__}: {e}") from None
            if W.shape == (m,):
                W = torch.diag(W)
            elif W.ndim == 3 and W.shape[1:] == (m, m) and W.shape[0] == keep.shape[0]:
                W = W[keep]
            elif W.shape != (m, m):
                raise ValueError(f"information must be a float, (m,), (m, m) or (M, m, m) with m = {m}, got {tuple(W.shape)}")
        if not bool(torch.isfinite(W).all()):
            raise ValueError("information contains non-finite values")
        if not torch.allclose(W, W.transpose(-1, -2)):
            raise ValueError("information matrices must be symmetric")
        if W.numel() and bool((torch.linalg.eigvalsh(W) < -1e-12 * W.abs().amax().clamp_min(1)).any()):
            raise ValueError("information matrices must be positive semi-definite")
        return W if W.ndim == 3 else W.unsqueeze(0)

    def __len__(self) -> int:
        return self.times.shape[0]

    def _check_kind(self, kind: str) -> None:
        if kind not in self.kinds:
            raise TypeError(f"{self.name} is defined for splines of kind {self.kinds}, not {kind!r}")

    def spline_times(self, spline: UniformSpline, params: dict[str, Tensor]) -> Tensor:
        """Measurement times on the spline's clock (t + τ), checked against its valid range."""
        t = self.times.to(spline.dtype)
        if self.time_offset:
            t = t + params[self.time_offset]
        if len(t):
            lo, hi = float(t.detach().min()), float(t.detach().max())
            slack = spline.time_slack(t.dtype)  # the rounding evaluate() accepts
            if lo < spline.t0 - slack or hi > spline.t_max + slack:
                raise TimeOutOfRange(
                    f"{self.name}: measurement times (with time offset) span [{lo:.6g}, {hi:.6g}] s, outside "
                    f"the spline's valid range [{spline.t0:.6g}, {spline.t_max:.6g}] s"
                )
        return t

    def residuals(self, spline: UniformSpline, params: dict[str, Tensor], method: str = "recursive") -> Tensor:
        """r (M, m) at the current estimate; differentiable w.r.t. the knots and parameters."""
        kind = self.check(spline, params)
        out = spline.evaluate(self.spline_times(spline, params), derivatives=self.derivatives, method=method)
        return self.predict(out, kind, params)

    def squared_norms(self, r: Tensor) -> Tensor:
        """s = rᵀ W r per residual (M,)."""
        return (r.unsqueeze(-2) @ self.information.to(r.dtype) @ r.unsqueeze(-1)).flatten()

    def cost(self, r: Tensor) -> Tensor:
        """½ Σ ρ(rᵀ W r), a scalar."""
        return 0.5 * self.loss.rho(self.squared_norms(r)).sum()

    @torch.no_grad()
    def linearize(self, spline: UniformSpline, params: dict[str, Tensor]) -> Linearization:
        """Residuals and analytic Jacobians at the current estimate (see :class:`Linearization`)."""
        kind = self.check(spline, params)
        t = self.spline_times(spline, params)
        extra = 1 if self.time_offset else 0
        out = spline.evaluate(t, derivatives=self.derivatives + extra)
        blocks = spline.jacobians(t, derivatives=self.derivatives)
        r = self.predict(out, kind, params)
        knot = self._knot_jacobian(out, blocks, kind, params, r)
        jac = self._parameter_jacobians(out, kind, params, r)
        if self.time_offset:
            jac[self.time_offset] = self._time_derivative(out, kind, params, r).unsqueeze(-1)
        return Linearization(r, blocks.start_index, knot, jac, self.information.to(r.dtype))


# ---- pose, orientation, position ---------------------------------------------------------------
def _as_rotations(measured: Tensor, what: str) -> Tensor:
    """(M, 3, 3) rotations, or (M, 4) quaternions (w, x, y, z) converted."""
    if measured.ndim == 2 and measured.shape[1] == 4:
        return so3.from_quaternion(measured / measured.norm(dim=-1, keepdim=True))
    if measured.ndim != 3 or measured.shape[1:] != (3, 3):
        raise ValueError(f"{what} measurements must be (M, 3, 3) rotations or (M, 4) quaternions, got {tuple(measured.shape)}")
    return measured


class OrientationResidual(Residual):
    """r = Log(R(t) R̃ᵀ) (3): the left orientation error; ∂r/∂δ = J_l⁻¹(r) J0 (rotation rows).

    measured: (M, 3, 3) rotations or (M, 4) quaternions (w, x, y, z), body → world.
    """

    dim, derivatives, kinds = 3, 0, ("so3", "se3", "so3xr3")

    def _standardize(self, measured: Tensor) -> Tensor:
        return _as_rotations(measured, "orientation")

    def predict(self, out, kind, params):
        R = _rotation(out.value, kind)
        return so3.log(R @ self.measured.to(R.dtype).transpose(-1, -2))

    def _knot_jacobian(self, out, blocks, kind, params, r):
        return _left(so3.left_jacobian_inv(r), _angular_rows(blocks.value, kind))

    def _time_derivative(self, out, kind, params, r):
        # The left error rate of R(t) is R ω (Ṙ Rᵀ = (R ω)^).
        R = _rotation(out.value, kind)
        return _apply(so3.left_jacobian_inv(r), _apply(R, _angular(out.velocity, kind)))


class PositionResidual(Residual):
    """r = p(t) − p̃ (3; Rd: d), world frame.

    For SE(3), a left perturbation Exp(ε) T moves p by ε_v + ε_ω × p, so ∂r/∂δ = [I, −p^] J0.
    """

    derivatives, kinds = 0, ("rd", "se3", "so3xr3")

    def __init__(self, times, measured, **kwargs) -> None:
        measured = _as_float_tensor(measured, "measured", times)
        self.dim = measured.shape[-1] if measured.ndim == 2 else 3
        super().__init__(times, measured, **kwargs)

    def _check_spline(self, spline, kind):
        expected = spline.tangent_dim if kind == "rd" else 3
        if self.dim != expected:
            raise ValueError(f"{self.name}: a {kind} spline has {expected}-D positions, got measurements (M, {self.dim})")

    def predict(self, out, kind, params):
        p = _position(out.value, kind)
        return p - self.measured.to(p.dtype)

    def _knot_jacobian(self, out, blocks, kind, params, r):
        if kind == "se3":
            p = _position(out.value, kind)
            eye = torch.eye(3, dtype=p.dtype, device=p.device).expand(*p.shape[:-1], 3, 3)
            return _left(torch.cat((eye, -so3.hat(p)), dim=-1), blocks.value)
        return _linear_rows(blocks.value, kind)

    def _time_derivative(self, out, kind, params, r):
        if kind == "se3":  # ṗ = R v
            return _apply(_rotation(out.value, kind), _linear(out.velocity, kind))
        return _linear(out.velocity, kind)


class PoseResidual(Residual):
    """The value error: SE3 r = Log(T(t) T̃⁻¹) (6, [v, ω]); SO3xR3 r = [p − p̃, Log(R R̃ᵀ)] (6);
    SO3 the orientation error (3); Rd the position error (d).

    measured: SE3/SO3xR3 (M, 4, 4), SO3 (M, 3, 3), Rd (M, d).
    """

    derivatives, kinds = 0, ("rd", "so3", "se3", "so3xr3")

    def __init__(self, times, measured, **kwargs) -> None:
        measured = _as_float_tensor(measured, "measured", times)
        if measured.ndim < 2:
            self.dim = 0  # rejected by _standardize
        else:
            self.dim = {(4, 4): 6, (3, 3): 3}.get(tuple(measured.shape[1:]), measured.shape[-1])
        super().__init__(times, measured, **kwargs)

    def _standardize(self, measured: Tensor) -> Tensor:
        if measured.ndim not in (2, 3):
            raise ValueError(f"pose measurements must be (M, 4, 4), (M, 3, 3) or (M, d), got {tuple(measured.shape)}")
        return measured

    def _check_kind(self, kind):
        super()._check_kind(kind)
        expected = {"se3": (4, 4), "so3xr3": (4, 4), "so3": (3, 3)}.get(kind, (self.dim,))
        if tuple(self.measured.shape[1:]) != expected:
            raise ValueError(f"pose measurements for a {kind} spline must be (M, {', '.join(map(str, expected))})")

    def predict(self, out, kind, params):
        X, Xm = out.value, self.measured.to(out.value.dtype)
        if kind == "se3":
            return se3.log(X @ se3.inverse(Xm))
        if kind == "so3":
            return so3.log(X @ Xm.transpose(-1, -2))
        if kind == "rd":
            return X - Xm
        r_p = X[..., :3, 3] - Xm[..., :3, 3]
        return torch.cat((r_p, so3.log(X[..., :3, :3] @ Xm[..., :3, :3].transpose(-1, -2))), dim=-1)

    def _knot_jacobian(self, out, blocks, kind, params, r):
        J0 = blocks.value
        if kind == "se3":
            return _left(se3.left_jacobian_inv(r), J0)
        if kind == "so3":
            return _left(so3.left_jacobian_inv(r), J0)
        if kind == "rd":
            return J0
        return torch.cat((J0[..., :3, :], _left(so3.left_jacobian_inv(r[..., 3:]), J0[..., 3:, :])), dim=-2)

    def _time_derivative(self, out, kind, params, r):
        X, xi = out.value, out.velocity
        if kind == "se3":  # left error rate of T(t): Adj_T ξ
            return _apply(se3.left_jacobian_inv(r), _apply(se3.adjoint(X), xi))
        if kind == "so3":
            return _apply(so3.left_jacobian_inv(r), _apply(X, xi))
        if kind == "rd":
            return xi
        rot = _apply(so3.left_jacobian_inv(r[..., 3:]), _apply(X[..., :3, :3], xi[..., 3:]))
        return torch.cat((xi[..., :3], rot), dim=-1)


# ---- derivatives -------------------------------------------------------------------------------
class _DerivativeResidual(Residual):
    """r = (r-th time derivative of the spline) − measured, in the spline's own output convention."""

    kinds = ("rd", "so3", "se3", "so3xr3")
    _field: str
    _next_field: str

    def __init__(self, times, measured, **kwargs) -> None:
        measured = _as_float_tensor(measured, "measured", times)
        self.dim = measured.shape[-1] if measured.ndim == 2 else 0  # 0: rejected by _standardize
        super().__init__(times, measured, **kwargs)

    def _check_kind(self, kind):
        super()._check_kind(kind)
        if kind in ("se3", "so3xr3") and self.dim != 6 or kind == "so3" and self.dim != 3:
            raise ValueError(f"{self.name}: a {kind} spline's derivatives have {6 if kind != 'so3' else 3} components, got {self.dim}")

    def _check_spline(self, spline, kind):
        if kind == "rd" and self.dim != spline.tangent_dim:
            raise ValueError(f"{self.name}: an R^{spline.tangent_dim} spline's derivatives have {spline.tangent_dim} components, got {self.dim}")

    def predict(self, out, kind, params):
        x = getattr(out, self._field)
        return x - self.measured.to(x.dtype)

    def _knot_jacobian(self, out, blocks, kind, params, r):
        return getattr(blocks, self._field)

    def _time_derivative(self, out, kind, params, r):
        return getattr(out, self._next_field)


class VelocityResidual(_DerivativeResidual):
    """r = v(t) − ṽ with v the spline's velocity output (SO3 ω; SE3 [v, ω] body; SO3xR3 [ṗ, ω]; Rd ṗ)."""

    derivatives, _field, _next_field = 1, "velocity", "acceleration"


class AccelerationResidual(_DerivativeResidual):
    """r = a(t) − ã with a the spline's acceleration output (same conventions as the velocity)."""

    derivatives, _field, _next_field = 2, "acceleration", "jerk"


# ---- IMU ---------------------------------------------------------------------------------------
class GyroscopeResidual(Residual):
    """r_ω = ω(t) − ω̃ + b_g (paper 000 eq. 69), body frame.

    Args:
        bias: name of a (3,) parameter b_g, or None for no bias.
    """

    dim, derivatives, kinds = 3, 1, ("so3", "se3", "so3xr3")

    def __init__(self, times, measured, *, bias: str | None = None, **kwargs) -> None:
        super().__init__(times, measured, **kwargs)
        self.bias = bias

    def parameter_names(self):
        return super().parameter_names() + ([self.bias] if self.bias else [])

    def parameter_shapes(self):
        return {**super().parameter_shapes(), **({self.bias: (3,)} if self.bias else {})}

    def predict(self, out, kind, params):
        w = _angular(out.velocity, kind)
        r = w - self.measured.to(w.dtype)
        return r + params[self.bias] if self.bias else r

    def _knot_jacobian(self, out, blocks, kind, params, r):
        return _angular_rows(blocks.velocity, kind)

    def _parameter_jacobians(self, out, kind, params, r):
        if not self.bias:
            return {}
        return {self.bias: _identity(r)}

    def _time_derivative(self, out, kind, params, r):
        return _angular(out.acceleration, kind)


class AccelerometerResidual(Residual):
    """r_a = R(t)ᵀ (p̈(t) + g) − ã + b_a (paper 000 eq. 70), body frame (specific force).

    Args:
        bias: name of a (3,) parameter b_a, or None.
        gravity: name of a (3,) parameter g (world frame, pointing up: ≈ [0, 0, 9.81] in ENU), or a
            fixed (3,) tensor.

    Knot Jacobians (y = p̈ + g, a_b = Rᵀ y; a left rotation step ε gives Rᵀ ← Rᵀ Exp(−ε)):
    SO3xR3  ∂r/∂δ = Rᵀ J2_p + Rᵀ y^ J0_R;
    SE3     a_b = ω × v + v̇ + Rᵀ g, ∂r/∂δ = ω^ J1_v − v^ J1_ω + J2_v + Rᵀ g^ J0_ω.
    """

    dim, derivatives, kinds = 3, 2, ("se3", "so3xr3")

    def __init__(self, times, measured, *, bias: str | None = None, gravity: str | Tensor = "gravity", **kwargs) -> None:
        super().__init__(times, measured, **kwargs)
        if not isinstance(gravity, str):
            if gravity is None or isinstance(gravity, bool):
                raise TypeError(f"gravity must be a parameter name or a (3,) tensor, got {gravity!r}")
            V.reject_meta(gravity, "gravity")
            if isinstance(gravity, Tensor) and gravity.device != self.measured.device:
                raise ValueError(f"gravity (on {gravity.device}) must be on the measurements' device ({self.measured.device})")
            try:
                gravity = torch.as_tensor(gravity, dtype=self.measured.dtype, device=self.measured.device)
            except (TypeError, ValueError, RuntimeError) as e:
                raise TypeError(f"gravity must be a parameter name or a (3,) tensor: {e}") from None
            if gravity.shape != (3,):
                raise ValueError(f"gravity must be a parameter name or a (3,) tensor, got shape {tuple(gravity.shape)}")
            if not bool(torch.isfinite(gravity).all()):
                raise ValueError(f"gravity contains non-finite values: {gravity.tolist()}")
        self.bias, self.gravity = bias, gravity

    def parameter_names(self):
        names = super().parameter_names() + ([self.bias] if self.bias else [])
        return names + ([self.gravity] if isinstance(self.gravity, str) else [])

    def parameter_shapes(self):
        shapes = {**super().parameter_shapes(), **({self.bias: (3,)} if self.bias else {})}
        return {**shapes, **({self.gravity: (3,)} if isinstance(self.gravity, str) else {})}

    def _check_spline(self, spline, kind):
        if not isinstance(self.gravity, str) and self.gravity.device != spline.device:
            raise ValueError(f"{self.name}: the fixed gravity (on {self.gravity.device}) must be on the spline's device ({spline.device})")

    def _g(self, params, like: Tensor) -> Tensor:
        g = params[self.gravity] if isinstance(self.gravity, str) else self.gravity
        return g.to(like.dtype)

    def _specific_force(self, out, kind, params) -> Tensor:
        R = _rotation(out.value, kind)
        g = self._g(params, R)
        if kind == "so3xr3":
            return _apply(R.transpose(-1, -2), out.acceleration[..., :3] + g)
        v, w = out.velocity[..., :3], out.velocity[..., 3:]
        return so3.cross(w, v) + out.acceleration[..., :3] + _apply(R.transpose(-1, -2), g)

    def predict(self, out, kind, params):
        a = self._specific_force(out, kind, params)
        r = a - self.measured.to(a.dtype)
        return r + params[self.bias] if self.bias else r

    def _knot_jacobian(self, out, blocks, kind, params, r):
        R = _rotation(out.value, kind)
        Rt = R.transpose(-1, -2)
        g = self._g(params, R)
        if kind == "so3xr3":
            y = out.acceleration[..., :3] + g
            return _left(Rt, blocks.acceleration[..., :3, :]) + _left(Rt @ so3.hat(y), blocks.value[..., 3:, :])
        v, w = out.velocity[..., :3], out.velocity[..., 3:]
        J1, J2, J0 = blocks.velocity, blocks.acceleration, blocks.value
        return (
            _left(so3.hat(w), J1[..., :3, :]) - _left(so3.hat(v), J1[..., 3:, :]) + J2[..., :3, :]
            + _left(Rt @ so3.hat(g).expand_as(Rt), J0[..., 3:, :])
        )

    def _parameter_jacobians(self, out, kind, params, r):
        jac = {}
        if self.bias:
            jac[self.bias] = _identity(r)
        if isinstance(self.gravity, str):
            jac[self.gravity] = _rotation(out.value, kind).transpose(-1, -2)
        return jac

    def _time_derivative(self, out, kind, params, r):
        R = _rotation(out.value, kind)
        w = _angular(out.velocity, kind)
        if kind == "so3xr3":  # d/dt Rᵀ y = −ω × (Rᵀ y) + Rᵀ p⃛
            a = self._specific_force(out, kind, params)
            return -so3.cross(w, a) + _apply(R.transpose(-1, -2), out.jerk[..., :3])
        v, w_dot = out.velocity[..., :3], out.acceleration[..., 3:]
        v_dot, v_ddot = out.acceleration[..., :3], out.jerk[..., :3]
        g_body = _apply(R.transpose(-1, -2), self._g(params, R))
        return so3.cross(w_dot, v) + so3.cross(w, v_dot) + v_ddot - so3.cross(w, g_body)
