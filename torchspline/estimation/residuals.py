"""Measurement residuals on a spline trajectory, batched over measurements, with analytic Jacobians.

Every residual type maps the spline's outputs at the measurement times (value, velocity,
acceleration — :class:`~torchspline.SplineEvaluation`) and the extra parameters it names (biases,
gravity, a time offset) to a residual r (M, m). Its Jacobians are assembled from the spline's O(k)
Jacobian blocks (:meth:`~torchspline.UniformSpline.jacobians`) w.r.t. the k knots active at each
measurement, so a residual never touches more than k consecutive knots: the normal equations stay
block-banded (see :mod:`.normal_equations`).

Conventions: knots are perturbed on the left, X ← Exp(δ) X; the knot tangent is D = 3
(SO3), 6 [v, ω] (SE3), 6 [translation, rotation] (SO3xR3), d (Rd). For the spline value the
Jacobian blocks J0 are those of the left error ε = Log(X' X⁻¹), so for an orientation or pose
residual r = Log(X(t) X̃⁻¹):

    r(δ) = Log(Exp(ε) Exp(r)) ≈ r + J_l⁻¹(r) ε   ⇒   ∂r/∂δ = J_l⁻¹(r) J0.

The J_l⁻¹(r) factor matters away from r = 0: the reference C++ code (basalt) uses J_l(r) there,
which is only right to first order in r (tests check both at residuals of 0.3–2 rad).

IMU residuals (Sommer et al., CVPR 2020, eq. 69–70; Geneva's notes eq. 24–27), with R(t) body → world:

    gyroscope      r_ω = T_g Qᵀ ω(t) − ω̃ + b_g                      ω: body angular velocity
    accelerometer  r_a = T_a Qᵀ f(t) − ã + b_a                       g: gravity "up" (≈ +9.81 e_z in ENU)
                   f = R(t)ᵀ (p̈(t) + g) + ω̇ × r + ω × (ω × r)       r: lever arm of the IMU in the body

Q (IMU → body), the intrinsics T (lower-triangular scale and misalignment) and the lever arm r are
optional parameters (identity / zero when not named).

Each residual asks the spline's kind (:class:`~torchspline.splines.SplineKind`) for what depends on
it: the rotation and position of a value, the value error and its Jacobian, the world velocity of
the position, and Rᵀ p̈ with its Jacobian (for SO(3)×R³ from the position spline; for the coupled
SE(3) spline ω × v + v̇, Sommer et al. eq. 40). A residual declares which kinds it supports through
:meth:`Residual.supports`.

Time offsets: a residual may name a scalar parameter τ (shape (1,)); a measurement stamped t is
then compared with the trajectory at t + τ, and ∂r/∂τ = dr/dt uses one more time derivative of the
spline (for the accelerometer, the jerk).
"""

from __future__ import annotations

import copy
from dataclasses import dataclass

import torch
from torch import Tensor

from .. import _validation as V
from ..lie import so3
from ..splines import SplineEvaluation, SplineKind, UniformSpline, check_spline
from ..splines.kind import apply as _apply
from .bias import BiasSpline, blend, blend_jacobian
from .robust import RobustLoss, TrivialLoss


class TimeOutOfRange(ValueError):
    """A measurement time (shifted by its time offset) fell outside the spline's valid range."""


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
    parameter_jacobians_in_tangent: False when the parameter Jacobians are w.r.t. the parameters'
    differential coordinates (:mod:`.parameters`; the residual classes), True when already
    w.r.t. the solver's tangent steps (forward-mode autograd, the marginalization prior).
    """

    residual: Tensor
    start_index: Tensor
    knot_jacobian: Tensor
    parameter_jacobians: dict[str, Tensor]
    information: Tensor
    parameter_jacobians_in_tangent: bool = False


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
    ``num_dropped`` says how many. The rows kept are checked as the splines check knots: measured
    rotations must be orthonormal with det +1 within :func:`~torchspline.manifold_tolerance`, and
    rigid transforms must have the last row [0, …, 0, 1] (ValueError naming the measurement; skipped
    under :func:`~torchspline.unchecked`). A :class:`~.solver.Problem` warns about a block left
    without rows.
    """

    dim: int  # m
    derivatives: int  # the highest spline time derivative the prediction uses
    autograd_jacobians = True  # whether jacobians="autograd" differentiates this block (else its own linearize)
    fixed_weight = False  # True: noise-level estimation leaves its information alone

    def __init__(
        self,
        times: Tensor,
        measured: Tensor,
        *,
        information=None,
        loss: RobustLoss | None = None,
        time_offset: str | None = None,
        name: str | None = None,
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
        self.name = name or type(self).__name__
        # The index of each kept row among the given measurements (for error messages).
        self._rows_given = torch.nonzero(keep).flatten()
        self._values_checked: set[str] = set()  # the kinds the measurements were checked against
        if V.checks_enabled():
            self._check_measured()
        self.information = self._information(information, keep)
        self.loss = loss if loss is not None else TrivialLoss()
        if not isinstance(self.loss, RobustLoss):
            raise TypeError(f"loss must be a RobustLoss, got {type(self.loss).__name__}")
        self.time_offset = time_offset

    # ---- per type -------------------------------------------------------------------------------
    def _standardize(self, measured: Tensor) -> Tensor:
        """Check the measurement shape (M, …) and convert to the stored form."""
        if measured.ndim != 2 or measured.shape[1] != self.dim:
            expected = f"(M, {self.dim})" if self.dim > 0 else "(M, m)"
            raise ValueError(f"{type(self).__name__} measurements must have shape {expected}, got {tuple(measured.shape)}")
        return measured

    def _check_measured(self) -> None:
        """Value checks of the kept measurements that need no spline (e.g. rotations); run at
        construction unless under ts.unchecked()."""

    def _check_measured_for(self, kind: SplineKind) -> None:
        """Value checks of the kept measurements that depend on the spline's kind, once per kind."""

    def _check_values_once(self, kind: SplineKind) -> None:
        if kind.name not in self._values_checked and V.checks_enabled():
            self._check_measured_for(kind)
            self._values_checked.add(kind.name)

    def predict(self, out: SplineEvaluation, kind: SplineKind, params: dict[str, Tensor]) -> Tensor:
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

    @classmethod
    def supports(cls, kind: SplineKind) -> bool:
        """Whether this residual type is defined for splines of ``kind``."""
        return True

    def check_kind(self, kind: SplineKind) -> None:
        """TypeError unless :meth:`supports` ``kind``; ValueError if the measurements do not fit it."""
        if not self.supports(kind):
            raise TypeError(f"{self.name} is not defined for {kind.name} splines")

    def _check_spline(self, spline: UniformSpline, kind: SplineKind) -> None:
        """Per-type checks of the measurements against the spline (e.g. its dimension)."""

    def check(self, spline: UniformSpline, params: dict[str, Tensor]) -> SplineKind:
        """Check the spline (kind, device) and the parameters this residual uses (present, tensors of
        the declared shape, finite, on the spline's device); returns the spline kind.

        Raises TypeError / ValueError, and KeyError for a name missing from ``params``.
        """
        check_spline(spline)
        kind = spline.kind
        self.check_kind(kind)
        if spline.device.type == "meta":
            raise ValueError(f"{self.name}: the spline is on the meta device")
        if self.times.device != spline.device:
            raise ValueError(
                f"{self.name}: the measurements (on {self.times.device}) must be on the spline's device ({spline.device})"
            )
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

    def rows(self, index: slice) -> Residual:
        """The same block restricted to the measurements ``index`` (a shallow copy sharing the
        tensors): for linearizing a long block in chunks of bounded memory."""
        part = copy.copy(self)
        part.times, part.measured = self.times[index], self.measured[index]
        part._rows_given = self._rows_given[index]
        if self.information.shape[0] > 1:
            part.information = self.information[index]
        return part

    def _time_shift(self, params: dict[str, Tensor]) -> Tensor | None:
        """What is added to the stamps to put them on the spline's clock: τ (1,), or per row (M,)."""
        return params[self.time_offset] if self.time_offset else None

    def _has_time_parameters(self) -> bool:
        """Whether a parameter moves the measurement times (then linearize() evaluates one more derivative)."""
        return bool(self.time_offset)

    def spline_times(self, spline: UniformSpline, params: dict[str, Tensor]) -> Tensor:
        """Measurement times on the spline's clock (t + τ), checked against its valid range."""
        t = self.times.to(spline.dtype)
        shift = self._time_shift(params)
        if shift is not None:
            t = t + shift.to(t.dtype)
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
        extra = 1 if self._has_time_parameters() else 0
        out = spline.evaluate(t, derivatives=self.derivatives + extra)
        blocks = spline.jacobians(t, derivatives=self.derivatives)
        r = self.predict(out, kind, params)
        knot = self._knot_jacobian(out, blocks, kind, params, r)
        jac = self._parameter_jacobians(out, kind, params, r)
        if self.time_offset:
            jac[self.time_offset] = self._time_derivative(out, kind, params, r).unsqueeze(-1)
        return Linearization(r, blocks.start_index, knot, jac, self.information.to(r.dtype))


# ---- pose, orientation, position ---------------------------------------------------------------
def check_measured_values(values: Tensor, rotation_size: int | None, rows: Tensor, name: str) -> None:
    """Raise ValueError unless every measured value (M, n, n) is a rotation (``rotation_size`` = n)
    or a rigid transform [[R, p], [0, 1]] with R (rotation_size × rotation_size) a rotation, within
    :func:`~torchspline.manifold_tolerance`; ``rotation_size`` None: no check (R^d). ``rows``: the
    index of each value among the given measurements, for the message."""
    if rotation_size is None or not len(values):
        return
    values = values.detach()
    tol = V.manifold_tolerance(values.dtype)
    n = values.shape[-1]
    if n != rotation_size:  # a transform: the last row must be [0, …, 0, 1]
        bottom = torch.zeros(n, dtype=values.dtype, device=values.device)
        bottom[-1] = 1.0
        err = (values[:, -1, :] - bottom).abs().amax(-1)
        bad = torch.nonzero(~(err <= tol)).flatten()  # (NaN counts as bad)
        if len(bad):
            i = int(bad[0])
            row = "[" + ", ".join(["0"] * (n - 1) + ["1"]) + "]"
            raise ValueError(
                f"{name}: measurement {int(rows[i])} is not a rigid transform: its last row differs from {row} "
                f"by {float(err[i]):.3g} > {tol:g}"
            )
        values = values[:, :rotation_size, :rotation_size]
    err, det = V.rotation_errors(values)
    bad = torch.nonzero(~(err <= tol)).flatten()
    what = "measurement {}" if n == rotation_size else "the rotation block of measurement {}"
    if len(bad):
        i = int(bad[0])
        raise ValueError(
            f"{name}: {what.format(int(rows[i]))} is not a rotation: max |RᵀR − I| = {float(err[i]):.3g} > {tol:g} "
            f"(ts.manifold_tolerance({values.dtype}); torchspline.so{rotation_size}.project cleans noisy rotations)"
        )
    bad = torch.nonzero(det < 0).flatten()
    if len(bad):
        i = int(bad[0])
        raise ValueError(f"{name}: {what.format(int(rows[i]))} is a reflection (det = {float(det[i]):.3g}), not a rotation")


def _as_rotations(measured: Tensor, what: str) -> Tensor:
    """(M, n, n) rotations, or (M, 4) quaternions (w, x, y, z) converted to (M, 3, 3)."""
    if measured.ndim == 2 and measured.shape[1] == 4:
        return so3.from_quaternion(measured / measured.norm(dim=-1, keepdim=True))
    if measured.ndim != 3 or measured.shape[1:] not in ((3, 3), (2, 2)):
        raise ValueError(
            f"{what} measurements must be (M, 3, 3) or (M, 2, 2) rotations or (M, 4) quaternions, got {tuple(measured.shape)}"
        )
    return measured


class OrientationResidual(Residual):
    """r = Log(R(t) R̃ᵀ): the left orientation error (3; planar kinds 1); ∂r/∂δ = J_l⁻¹(r) J0
    (rotation rows).

    measured: (M, 3, 3) rotations or (M, 4) quaternions (w, x, y, z), body → world; (M, 2, 2) for
    the planar kinds.
    """

    derivatives = 0

    def __init__(self, times, measured, **kwargs) -> None:
        measured = _as_float_tensor(measured, "measured", times)
        self.dim = 1 if measured.ndim == 3 and tuple(measured.shape[1:]) == (2, 2) else 3
        if V.checks_enabled() and measured.ndim == 2 and measured.shape[1] == 4:
            # A zero quaternion is no rotation and no dropout (it would become NaN and be dropped).
            zero = torch.isfinite(measured).all(1) & (measured.detach().norm(dim=1) < 1e-6)
            t = _as_float_tensor(times, "times", measured)
            if t.shape == zero.shape:
                zero &= torch.isfinite(t)
            if bool(zero.any()):
                raise ValueError(
                    f"{kwargs.get('name') or type(self).__name__}: measurement {int(torch.nonzero(zero)[0])} is the zero "
                    "quaternion, not a rotation"
                )
        super().__init__(times, measured, **kwargs)

    def _standardize(self, measured: Tensor) -> Tensor:
        return _as_rotations(measured, "orientation")

    def _check_measured(self):
        if self.measured.ndim == 3:  # (quaternions were normalized into rotations)
            check_measured_values(self.measured, self.measured.shape[-1], self._rows_given, self.name)

    @classmethod
    def supports(cls, kind):
        return kind.rotation_group is not None

    def check_kind(self, kind):
        super().check_kind(kind)
        n = kind.rotation_matrix_size
        if tuple(self.measured.shape[1:]) != (n, n):
            raise ValueError(
                f"{self.name}: orientations for a {kind.name} spline must be (M, {n}, {n}), got {tuple(self.measured.shape)}"
            )

    def predict(self, out, kind, params):
        R = kind.rotation(out.value)
        return kind.rotation_group.log(R @ self.measured.to(R.dtype).transpose(-1, -2))

    def _knot_jacobian(self, out, blocks, kind, params, r):
        return _left(kind.rotation_group.left_jacobian_inv(r), kind.angular_rows(blocks.value))

    def _time_derivative(self, out, kind, params, r):
        # The left error rate of R(t) is Adj_R ω (Ṙ Rᵀ = (Adj_R ω)^; SO(3): R ω, SO(2): ω).
        rot = kind.rotation_group
        R = kind.rotation(out.value)
        return _apply(rot.left_jacobian_inv(r), _apply(rot.adjoint(R), kind.angular(out.velocity)))


class PositionResidual(Residual):
    """r = p(t) − p̃ (the kind's position size: 3, 2 or d), world frame.

    The knot Jacobian comes from the kind (e.g. for SE(3) a left step Exp(ε) T moves p by
    ε_v + ε_ω × p, so ∂r/∂δ = [I, −p^] J0).
    """

    derivatives = 0

    def __init__(self, times, measured, **kwargs) -> None:
        measured = _as_float_tensor(measured, "measured", times)
        self.dim = measured.shape[-1] if measured.ndim == 2 else 3
        super().__init__(times, measured, **kwargs)

    @classmethod
    def supports(cls, kind):
        return kind.position_dim is not None

    def _check_spline(self, spline, kind):
        if self.dim != kind.position_dim:
            raise ValueError(
                f"{self.name}: a {kind.name} spline has {kind.position_dim}-D positions, got measurements (M, {self.dim})"
            )

    def predict(self, out, kind, params):
        p = kind.position(out.value)
        return p - self.measured.to(p.dtype)

    def _knot_jacobian(self, out, blocks, kind, params, r):
        return kind.position_jacobian(out.value, blocks.value)

    def _time_derivative(self, out, kind, params, r):
        return kind.position_rate(out.value, out.velocity)


class PoseResidual(Residual):
    """The value error of the spline's kind: SE(3) r = Log(T(t) T̃⁻¹) (6, [v, ω]); SO(3)×R³
    r = [p − p̃, Log(R R̃ᵀ)] (6); SO(3) the orientation error (3); R^d the position error (d);
    SE(2) and SO(2) like SE(3) and SO(3).

    measured: (M, *value_shape) of the kind: SE3/SO3xR3 (M, 4, 4), SO3 and SE2 (M, 3, 3), SO2
    (M, 2, 2), Rd (M, d). ∂r/∂δ = J_l⁻¹(r) J0 (block-wise for SO(3)×R³).
    """

    derivatives = 0

    def __init__(self, times, measured, **kwargs) -> None:
        measured = _as_float_tensor(measured, "measured", times)
        if measured.ndim < 2:
            self.dim = 0  # rejected by _standardize
        else:
            # The error size of a matrix value (n, n): n(n−1)/2 rotational + (n−1) translational for
            # the rigid-motion kinds; fixed against the spline's kind in check_kind.
            self.dim = {(4, 4): 6, (3, 3): 3, (2, 2): 1}.get(tuple(measured.shape[1:]), measured.shape[-1])
        super().__init__(times, measured, **kwargs)

    def _standardize(self, measured: Tensor) -> Tensor:
        if measured.ndim not in (2, 3):
            raise ValueError(f"pose measurements must be (M, n, n) matrices or (M, d) vectors, got {tuple(measured.shape)}")
        return measured

    def _check_measured(self):
        # (4, 4): [[R, p], [0, 1]] for SE(3) and SO(3)×R³; (2, 2): an SO(2) rotation. A (3, 3)
        # value is an SO(3) rotation or an SE(2) transform: checked against the spline's kind.
        size = {(4, 4): 3, (2, 2): 2}.get(tuple(self.measured.shape[1:]))
        if size is not None:
            check_measured_values(self.measured, size, self._rows_given, self.name)

    def _check_measured_for(self, kind):
        check_measured_values(self.measured, kind.rotation_matrix_size, self._rows_given, self.name)

    def check_kind(self, kind):
        super().check_kind(kind)
        if tuple(self.measured.shape[1:]) != kind.value_shape:
            raise ValueError(
                f"pose measurements for a {kind.name} spline must be {kind.describe_value()}, got {tuple(self.measured.shape)}"
            )
        self._check_values_once(kind)

    def predict(self, out, kind, params):
        return kind.error(out.value, self.measured.to(out.value.dtype))

    def _knot_jacobian(self, out, blocks, kind, params, r):
        return _left(kind.error_jacobian(r), blocks.value)

    def _time_derivative(self, out, kind, params, r):
        return _apply(kind.error_jacobian(r), kind.left_velocity(out.value, out.velocity))


# ---- derivatives -------------------------------------------------------------------------------
class _DerivativeResidual(Residual):
    """r = (r-th time derivative of the spline) − measured, in the spline's own output convention."""

    _field: str
    _next_field: str

    def __init__(self, times, measured, **kwargs) -> None:
        measured = _as_float_tensor(measured, "measured", times)
        self.dim = measured.shape[-1] if measured.ndim == 2 else 0  # 0: rejected by _standardize
        super().__init__(times, measured, **kwargs)

    def check_kind(self, kind):
        super().check_kind(kind)
        if self.dim != kind.tangent_dim:
            raise ValueError(
                f"{self.name}: a {kind.name} spline's derivatives have {kind.tangent_dim} components, got {self.dim}"
            )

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
TRIANGULAR_ROWS, TRIANGULAR_COLUMNS = (0, 1, 1, 2, 2, 2), (0, 0, 1, 0, 1, 2)
IDENTITY_INTRINSICS = (1.0, 0.0, 1.0, 0.0, 0.0, 1.0)  # the (6,) entries of T = I


def triangular(entries: Tensor) -> Tensor:
    """The lower-triangular 3×3 matrix T of a (6,) parameter, row by row: [T00, T10, T11, T20, T21, T22]."""
    T = entries.new_zeros(3, 3)
    T[TRIANGULAR_ROWS, TRIANGULAR_COLUMNS] = entries
    return T


def _triangular_jacobian(x: Tensor) -> Tensor:
    """∂(T x)/∂(entries of T) (M, 3, 6): entry (i, j) of T contributes x_j to row i."""
    J = x.new_zeros(len(x), 3, 6)
    for e, (i, j) in enumerate(zip(TRIANGULAR_ROWS, TRIANGULAR_COLUMNS)):
        J[:, i, e] = x[:, j]
    return J


class _ImuResidual(Residual):
    """What the gyroscope and the accelerometer share: a bias and the sensor's calibration.

    A 3-axis IMU reading is s = T Qᵀ v + b (+ noise) for the body-frame quantity v (angular rate or
    specific force): Q (IMU → body) is the rotation of the sensor axes in the body frame whose pose
    the spline holds, T a lower-triangular scale-and-misalignment matrix (the intrinsics; Kalibr's
    model, 6 parameters), b the bias. Each of them is optional and named by a parameter:

        bias: (3,) (or (1,) for a planar gyroscope), Euclidean; with ``bias_spline`` (a
            :class:`~.bias.BiasSpline` of N knots) the knots of a bias that drifts, (N·3,) (or
            (N,)), knot-major: ``b.view(N, 3)[j]`` is knot j's xyz.
        rotation: (3, 3), a :class:`~.parameters.Rotation` parameter (left steps Q ← Exp(φ) Q).
        intrinsics: (6,), the entries of T row by row (:func:`triangular`; T = I is
            ``IDENTITY_INTRINSICS``), Euclidean.

    With A = T Qᵀ: ∂s/∂v = A, ∂s/∂φ = T Qᵀ v^ (Qᵀ ← Qᵀ Exp(−φ)), ∂s/∂T from x = Qᵀ v.

    A bias spline: the bias at row m is b(t_m) = Σ_j w_j(t_m) b_{s_m + j} (the k knots of t_m's
    segment, :meth:`~.bias.BiasSpline.locate`), so ∂r/∂b_j = w_j(t_m) I (dense over the knots,
    (M, m, N·m), as the solver's extra Jacobians are). t_m is the measurement's own stamp, on the
    sensor's clock: a time offset τ shifts the trajectory query to t_m + τ, not the bias (the bias
    is a property of the sensor, sampled with its readings), and ∂r/∂τ has no bias term. The
    weights are computed once, at construction (times outside the bias spline raise ValueError
    there), and sliced by :meth:`rows`. The native kernels (:mod:`.fused`) take only constant
    biases: a block with a bias spline is linearized by the torch path.
    """

    def __init__(self, times, measured, *, bias=None, rotation=None, intrinsics=None, bias_spline=None, **kwargs) -> None:
        super().__init__(times, measured, **kwargs)
        for what, value in (("bias", bias), ("rotation", rotation), ("intrinsics", intrinsics)):
            if value is not None and not isinstance(value, str):
                raise TypeError(f"{what} must be a parameter name or None, got {type(value).__name__}")
        self.bias, self.rotation, self.intrinsics = bias, rotation, intrinsics
        self.bias_spline = bias_spline
        if bias_spline is not None:
            if not isinstance(bias_spline, BiasSpline):
                raise TypeError(f"bias_spline must be a BiasSpline or None, got {type(bias_spline).__name__}")
            if bias is None:
                raise ValueError(f"{self.name}: a bias_spline needs bias= the name of the parameter holding its knots")
            # The kept rows' stamps (sensor clock, not shifted by a time offset).
            self._bias_start, self._bias_weights = bias_spline.locate(self.times, f"{self.name}: measurement times")

    def rows(self, index: slice) -> Residual:
        part = super().rows(index)
        assert isinstance(part, _ImuResidual)  # a copy of self (as in ReprojectionResidual.rows)
        if self.bias_spline is not None:
            part._bias_start, part._bias_weights = self._bias_start[index], self._bias_weights[index]
        return part

    def parameter_names(self):
        names = super().parameter_names()
        return names + [n for n in (self.bias, self.rotation, self.intrinsics) if n]

    def parameter_shapes(self):
        shapes = dict(super().parameter_shapes())
        if self.bias:
            shapes[self.bias] = (self.dim,) if self.bias_spline is None else self.bias_spline.parameter_shape(self.dim)
        if self.rotation:
            shapes[self.rotation] = (3, 3)
        if self.intrinsics:
            shapes[self.intrinsics] = (6,)
        return shapes

    def check_kind(self, kind):
        super().check_kind(kind)
        if self.dim != 3 and (self.rotation or self.intrinsics):
            raise ValueError(f"{self.name}: a sensor rotation or intrinsics need a 3-axis sensor, got {self.dim} axes")

    def _sensor_matrix(self, params, like: Tensor) -> Tensor | None:
        """A = T Qᵀ (3, 3), or None when the sensor is the body frame with unit scale."""
        A = None
        if self.rotation:
            A = params[self.rotation].to(like.dtype).transpose(0, 1)
        if self.intrinsics:
            T = triangular(params[self.intrinsics].to(like.dtype))
            A = T if A is None else T @ A
        return A

    def _sensor(self, v: Tensor, params) -> Tensor:
        """T Qᵀ v (M, 3): a body-frame quantity as the sensor reports it (before the bias)."""
        A = self._sensor_matrix(params, v)
        return v if A is None else _apply(A, v)

    def _sensor_blocks(self, J: Tensor, params) -> Tensor:
        """A applied to Jacobian blocks (M, k, 3, D)."""
        A = self._sensor_matrix(params, J)
        return J if A is None else A @ J

    def _bias_value(self, params, like: Tensor) -> Tensor:
        """The bias: (m,) constant, or (M, m) at each row's stamp from the bias spline's knots."""
        b = params[self.bias].to(like.dtype)
        if self.bias_spline is None:
            return b
        return blend(b.view(self.bias_spline.num_knots, self.dim), self._bias_start, self._bias_weights)

    def _measurement(self, v: Tensor, params) -> Tensor:
        r = self._sensor(v, params) - self.measured.to(v.dtype)
        return r + self._bias_value(params, r) if self.bias else r

    def _calibration_jacobians(self, v: Tensor, params) -> dict[str, Tensor]:
        """∂r/∂(bias, rotation, intrinsics) at the body-frame quantity v (M, 3)."""
        jac = {}
        if self.bias and self.bias_spline is None:
            jac[self.bias] = _identity(v)
        elif self.bias:
            s = self.bias_spline
            jac[self.bias] = blend_jacobian(self._bias_start, self._bias_weights, s.num_knots, self.dim, v.dtype)
        x = v
        if self.rotation:
            Qt = params[self.rotation].to(v.dtype).transpose(0, 1)
            x = _apply(Qt, v)
            J = Qt @ so3.hat(v)  # Qᵀ v^ : a left step of Q rotates the sensor axes by Exp(φ)
            if self.intrinsics:
                J = triangular(params[self.intrinsics].to(v.dtype)) @ J
            jac[self.rotation] = J
        if self.intrinsics:
            jac[self.intrinsics] = _triangular_jacobian(x)
        return jac


class GyroscopeResidual(_ImuResidual):
    """r_ω = T Qᵀ ω(t) − ω̃ + b_g (Sommer et al. eq. 69 with a calibrated sensor), body frame;
    (M, 3), or (M, 1) yaw rates for the planar kinds.

    Args:
        bias: name of a parameter b_g of the measurements' size, or None for no bias.
        bias_spline: a :class:`~.bias.BiasSpline`: ``bias`` then holds its knots (N·m,), a bias
            that drifts (see :class:`_ImuResidual`); None: a constant bias.
        rotation, intrinsics: names of the IMU-to-body rotation Q and the intrinsics T, or None
            (see :class:`_ImuResidual`; 3-axis sensors only).
    """

    derivatives = 1

    def __init__(
        self, times, measured, *, bias: str | None = None, bias_spline=None, rotation=None, intrinsics=None, **kwargs
    ) -> None:
        measured = _as_float_tensor(measured, "measured", times)
        self.dim = 1 if measured.ndim == 2 and measured.shape[1] == 1 else 3
        super().__init__(times, measured, bias=bias, bias_spline=bias_spline, rotation=rotation, intrinsics=intrinsics, **kwargs)

    @classmethod
    def supports(cls, kind):
        return kind.rotation_group is not None

    def check_kind(self, kind):
        super().check_kind(kind)
        size = kind.rotation_tangent_dim
        if self.dim != size:
            raise ValueError(f"{self.name}: a {kind.name} spline's angular velocity has {size} components, got {self.dim}")

    def predict(self, out, kind, params):
        return self._measurement(kind.angular(out.velocity), params)

    def _knot_jacobian(self, out, blocks, kind, params, r):
        return self._sensor_blocks(kind.angular_rows(blocks.velocity), params)

    def _parameter_jacobians(self, out, kind, params, r):
        return self._calibration_jacobians(kind.angular(out.velocity), params)

    def _time_derivative(self, out, kind, params, r):
        return self._sensor(kind.angular(out.acceleration), params)


def _lever_arm_acceleration(w: Tensor, w_dot: Tensor, lever: Tensor) -> Tensor:
    """ω̇ × r + ω × (ω × r) (M, 3): the acceleration of a point r fixed in the body, relative to
    the body origin, in the body frame."""
    return so3.cross(w_dot, lever.expand_as(w)) + so3.cross(w, so3.cross(w, lever.expand_as(w)))


class AccelerometerResidual(_ImuResidual):
    """r_a = T Qᵀ f(t) − ã + b_a, with f the specific force at the IMU point in the body frame:

        f = Rᵀ (p̈ + g) + ω̇ × r + ω × (ω × r)

    (Sommer et al. eq. 70 for r = 0). p̈ is the acceleration of the body origin whose pose the
    spline holds, r the lever arm (the IMU's origin in the body frame), ω the body angular
    velocity; the last two terms are the tangential and centripetal acceleration of the IMU point.

    Args:
        bias: name of a (3,) parameter b_a, or None.
        bias_spline: a :class:`~.bias.BiasSpline`: ``bias`` then holds its knots (N·3,), a bias
            that drifts (see :class:`_ImuResidual`); None: a constant bias.
        gravity: name of a (3,) parameter g (world frame, pointing up: ≈ [0, 0, 9.81] in ENU), or a
            fixed (3,) tensor. As a :class:`~.parameters.Sphere` parameter it is a direction of
            fixed magnitude.
        lever_arm: name of a (3,) parameter r [m], or None (the IMU at the body origin).
        rotation, intrinsics: names of the IMU-to-body rotation Q and the intrinsics T, or None
            (see :class:`_ImuResidual`).

    Jacobians: with a_lin = Rᵀ p̈ from the kind (:meth:`~torchspline.splines.SplineKind.body_acceleration`)
    and A = T Qᵀ, ∂r/∂δ = A (∂a_lin/∂δ + Rᵀ g^ J0_R − r^ ∂ω̇/∂δ + (ω rᵀ + (ω·r) I − 2 r ωᵀ) ∂ω/∂δ)
    (a left rotation step ε gives Rᵀ ← Rᵀ Exp(−ε)), ∂r/∂r = A (ω̇^ + ω^ ω^), ∂r/∂g = A Rᵀ, and
    dr/dt = A (d a_lin/dt − ω × (Rᵀ g) + ω̈ × r + ω̇ × (ω × r) + ω × (ω̇ × r)). Defined for the
    kinds of 3-D rigid motion (SE(3), SO(3)×R³).
    """

    dim, derivatives = 3, 2

    def __init__(
        self,
        times,
        measured,
        *,
        bias: str | None = None,
        bias_spline=None,
        gravity: str | Tensor = "gravity",
        lever_arm: str | None = None,
        rotation: str | None = None,
        intrinsics: str | None = None,
        **kwargs,
    ) -> None:
        super().__init__(times, measured, bias=bias, bias_spline=bias_spline, rotation=rotation, intrinsics=intrinsics, **kwargs)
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
        if lever_arm is not None and not isinstance(lever_arm, str):
            raise TypeError(f"lever_arm must be a parameter name or None, got {type(lever_arm).__name__}")
        self.gravity, self.lever_arm = gravity, lever_arm

    def parameter_names(self):
        names = super().parameter_names()
        return names + [n for n in (self.gravity if isinstance(self.gravity, str) else None, self.lever_arm) if n]

    def parameter_shapes(self):
        shapes = dict(super().parameter_shapes())
        if isinstance(self.gravity, str):
            shapes[self.gravity] = (3,)
        if self.lever_arm:
            shapes[self.lever_arm] = (3,)
        return shapes

    @classmethod
    def supports(cls, kind):
        return kind.supports_accelerometer

    def _check_spline(self, spline, kind):
        if not isinstance(self.gravity, str) and self.gravity.device != spline.device:
            raise ValueError(
                f"{self.name}: the fixed gravity (on {self.gravity.device}) must be on the spline's device ({spline.device})"
            )

    def _g(self, params, like: Tensor) -> Tensor:
        g = params[self.gravity] if isinstance(self.gravity, str) else self.gravity
        return g.to(like.dtype)

    def _body_gravity(self, out, kind, params) -> Tensor:
        R = kind.rotation(out.value)
        return _apply(R.transpose(-1, -2), self._g(params, R))

    def specific_force(self, out, kind: SplineKind, params: dict[str, Tensor]) -> Tensor:
        """f (M, 3): the specific force at the IMU point in the body frame (before T Qᵀ and the bias), from
        the spline outputs ``out`` (a :class:`~torchspline.SplineEvaluation` with the acceleration)."""
        f = kind.body_acceleration(out) + self._body_gravity(out, kind, params)
        if self.lever_arm:
            w, w_dot = kind.angular(out.velocity), kind.angular(out.acceleration)
            f = f + _lever_arm_acceleration(w, w_dot, params[self.lever_arm].to(f.dtype))
        return f

    def predict(self, out, kind, params):
        return self._measurement(self.specific_force(out, kind, params), params)

    def _knot_jacobian(self, out, blocks, kind, params, r):
        Rt = kind.rotation(out.value).transpose(-1, -2)
        g = self._g(params, Rt)
        J = kind.body_acceleration_jacobian(out, blocks) + _left(Rt @ so3.hat(g).expand_as(Rt), kind.angular_rows(blocks.value))
        if self.lever_arm:
            lever = params[self.lever_arm].to(Rt.dtype)
            w = kind.angular(out.velocity)
            eye = torch.eye(3, dtype=w.dtype, device=w.device)
            # d/dω [ω × (ω × r)] = d/dω [ω (ω·r) − r |ω|²] = ω rᵀ + (ω·r) I − 2 r ωᵀ
            dw = w[:, :, None] * lever + (w @ lever)[:, None, None] * eye - 2 * lever[:, None] * w[:, None, :]
            J = J - so3.hat(lever) @ kind.angular_rows(blocks.acceleration) + _left(dw, kind.angular_rows(blocks.velocity))
        return self._sensor_blocks(J, params)

    def _parameter_jacobians(self, out, kind, params, r):
        jac = self._calibration_jacobians(self.specific_force(out, kind, params), params)
        A = self._sensor_matrix(params, r)
        if isinstance(self.gravity, str):
            Rt = kind.rotation(out.value).transpose(-1, -2)
            jac[self.gravity] = Rt if A is None else A @ Rt
        if self.lever_arm:
            w, w_dot = kind.angular(out.velocity), kind.angular(out.acceleration)
            W = so3.hat(w)
            J = so3.hat(w_dot) + W @ W
            jac[self.lever_arm] = J if A is None else A @ J
        return jac

    def _time_derivative(self, out, kind, params, r):
        w = kind.angular(out.velocity)
        rate = kind.body_acceleration_rate(out) - so3.cross(w, self._body_gravity(out, kind, params))
        if self.lever_arm:
            lever = params[self.lever_arm].to(w.dtype).expand_as(w)
            w_dot, w_ddot = kind.angular(out.acceleration), kind.angular(out.jerk)
            rate = rate + so3.cross(w_ddot, lever) + so3.cross(w_dot, so3.cross(w, lever)) + so3.cross(w, so3.cross(w_dot, lever))
        return self._sensor(rate, params)
