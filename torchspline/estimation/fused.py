"""The solver's hot path in one native call per residual block: evaluate, linearize and accumulate.

For the residual blocks of a rigid-body problem — :class:`~.residuals.OrientationResidual`,
:class:`~.residuals.PositionResidual`, :class:`~.residuals.PoseResidual`,
:class:`~.residuals.GyroscopeResidual` and :class:`~.residuals.AccelerometerResidual` on an
SO(3)×R³ or SE(3) spline (float64, CPU, native kernels built and selected) — the C++ operator
``torch.ops.torchspline.rigid_residual_add`` (torchspline/csrc/residual_kernels.cpp) computes, per
measurement, the spline's value, derivatives and knot Jacobian blocks, the residual, its Jacobians
w.r.t. the knots and the free parameters (biases, gravity, lever arm, IMU rotation, intrinsics,
time offset, each mapped to its tangent step), the robust weight, and adds them straight into the
:class:`~.normal_equations.BandedNormalEquations`; it returns the block's cost ½ Σ ρ(rᵀ W r). The
same operator without the Jacobians gives the cost of a trial step. No tensor per intermediate
is formed: on 185 s of BROAD at 25 ms knots (212,040 residuals) one linearization takes
0.17–0.23 s instead of 0.74–1.10 s through the torch Jacobians and ``normal_add`` (2 threads).

Everything else — other residual types, subclasses, IMU blocks with a bias spline
(:class:`~.bias.BiasSpline`), other kinds, float32, other devices, the
torch kernels, ``jacobians="autograd"``, the product-rule derivatives — takes the torch path
(:meth:`~.residuals.Residual.linearize` and :meth:`~.normal_equations.BandedNormalEquations.add`),
which is also the oracle of the tests (tests/estimation/test_fused_residuals.py: the same
normal equations and cost to 1e-12).
"""

from __future__ import annotations

import torch
from torch import Tensor

from ..splines import _native, kernels
from . import residuals as R
from .robust import CauchyLoss, HuberLoss, TrivialLoss

KINDS = {"so3xr3": 0, "se3": 1}
RESIDUALS = {
    R.OrientationResidual: 0,
    R.PositionResidual: 1,
    R.PoseResidual: 2,
    R.GyroscopeResidual: 3,
    R.AccelerometerResidual: 4,
}
# Parameter roles in the operator's order, with the size of each one's differential coordinates.
ROLES = ("bias", "gravity", "lever_arm", "rotation", "intrinsics", "time_offset")
AMBIENT = {"bias": 3, "gravity": 3, "lever_arm": 3, "rotation": 3, "intrinsics": 6, "time_offset": 1}
DERIVATIVE_ROWS = 4  # blending rows up to the jerk (an accelerometer with a free time offset)


def _loss_code(loss) -> tuple[int, float] | None:
    """The operator's (loss, scale) for the robust losses it implements, else None."""
    if type(loss) is TrivialLoss:
        return 0, 1.0
    if type(loss) is HuberLoss:
        return 1, float(loss.delta)
    if type(loss) is CauchyLoss:
        return 2, float(loss.scale)
    return None


def applies(problem, res) -> bool:
    """Whether ``res`` of ``problem`` is linearized by the native operator (see the module docstring)."""
    s = problem.spline
    return (
        _native.AVAILABLE
        and kernels.get_kernels() == "native"
        and type(res) in RESIDUALS
        and s.kind.name in KINDS
        and s.dtype == torch.float64
        and s.device.type == "cpu"
        and 2 <= s.order <= 16
        and res.dim in (3, 6)
        and _loss_code(res.loss) is not None
        and len(res) > 0
        # The operator's bias is one (3,) vector per block; a bias spline (per-row bias, (M, 3, N·3)
        # Jacobian) takes the torch path.
        and getattr(res, "bias_spline", None) is None
    )


def _role_names(res) -> dict[str, str | None]:
    """The parameter each role of ``res`` names (None: not used)."""
    gravity = getattr(res, "gravity", None)
    return {
        "bias": getattr(res, "bias", None),
        "gravity": gravity if isinstance(gravity, str) else None,
        "lever_arm": getattr(res, "lever_arm", None),
        "rotation": getattr(res, "rotation", None),
        "intrinsics": getattr(res, "intrinsics", None),
        "time_offset": res.time_offset,
    }


def _parameters(problem, res, values=None) -> tuple[Tensor, Tensor, Tensor]:
    """The operator's params (24,), slots (6, 2) and maps (6, 6, 6) for ``res`` (parameter values
    from ``values``, default the problem's)."""
    values, names = problem.parameters if values is None else values, _role_names(res)
    params = torch.zeros(24, dtype=torch.float64)
    slots = torch.full((6, 2), -2, dtype=torch.long)
    maps = torch.zeros(6, 6, 6, dtype=torch.float64)
    gravity = getattr(res, "gravity", None)
    if isinstance(gravity, Tensor):  # a fixed gravity vector
        params[3:6] = gravity.to(torch.float64)
        slots[1, 0] = -1
    where = {
        "bias": slice(0, 3),
        "gravity": slice(3, 6),
        "lever_arm": slice(6, 9),
        "rotation": slice(9, 18),
        "intrinsics": slice(18, 24),
    }
    for role_index, role in enumerate(ROLES):
        name = names[role]
        if name is None:
            continue
        value = values[name].to(torch.float64)
        if role in where:
            params[where[role]] = value.reshape(-1)
        if name not in problem.offsets:
            slots[role_index, 0] = -1  # used, held fixed
            continue
        space = problem.spaces[name]
        ambient = AMBIENT[role]
        tangent = space.tangent_jacobian(value, torch.eye(ambient, dtype=torch.float64).unsqueeze(0))[0]  # (ambient, t)
        slots[role_index] = torch.tensor([problem.offsets[name], tangent.shape[-1]])
        maps[role_index, :ambient, : tangent.shape[-1]] = tangent
    return params, slots, maps


def _spline_tables(spline):
    """(knots, differences, pullback, points, coefficients, point coefficients) for the operator."""
    kernel, tables = spline.kernel, spline.knot_tables()
    if spline.kind.name == "so3xr3":
        rotation, position = kernel.rotation, kernel.position
        rot, pos = tables
        points = pos["flat"][0]
        point_coefficients = position.per_second_coefficients(DERIVATIVE_ROWS, torch.float64, spline.dt)
    else:
        rotation, rot = kernel, tables
        points = point_coefficients = torch.empty(0, dtype=torch.float64)
    coefficients = rotation.per_second_coefficients(DERIVATIVE_ROWS, torch.float64, spline.dt)
    return rot["flat"][0], rot["d"][0], rotation._pullback(rot)[0], points, coefficients, point_coefficients


def native_tables_ready(spline) -> bool:
    """Whether the spline's kernel tables are the native ones (the knots passed the native checks)."""
    tables = spline.knot_tables()
    first = tables[0] if isinstance(tables, tuple) else tables
    return isinstance(first, dict) and first.get("native", False)


def _operator_inputs(problem, res, params=None) -> tuple:
    """The arguments the operators share after their outputs: kind, residual, spline tables,
    segment and unit times, measurements, information, parameters (``params``, default the
    problem's), loss."""
    spline, params = problem.spline, problem.parameters if params is None else params
    kind = res.check(spline, params)
    t = res.spline_times(spline, params)
    start, u = spline.grid.locate(t)
    knots, d, K, points, coefficients, point_coefficients = _spline_tables(spline)
    values, slots, maps = _parameters(problem, res, params)
    code = _loss_code(res.loss)
    if code is None:
        raise TypeError(f"{res.name}: the fused kernels do not implement {type(res.loss).__name__} (check applies() first)")
    loss, scale = code
    measured = res.measured.to(torch.float64).contiguous()
    W = res.information.to(torch.float64).contiguous()
    return (
        KINDS[kind.name], RESIDUALS[type(res)], knots, d, K, points, coefficients, point_coefficients, start.contiguous(),
        u.to(torch.float64).contiguous(), measured, W, values, slots, maps, loss, scale,
    )  # fmt: skip


@torch.no_grad()
def misfit_pass(problem, res, out: Tensor, noise: Tensor | None, *, K: Tensor | None = None, steps=None, segment=None) -> None:
    """One pass of :func:`~.solver.misfit_uncertainty` over ``res`` natively: without ``K`` the
    probes' gradient out (N·D + E, P) += Jᵀ u; with K = A⁻¹ B (N·D, E) the segment scores out
    (S, E, 1 + P) += J̃ᵀ [W r, u − W J h] in the rows ``segment`` (M,), h = ``steps``. ``noise``
    (M, m, P): the probes' W^½ z for the information W (the robust weight is applied inside)."""
    empty = torch.empty(0, dtype=torch.float64)
    torch.ops.torchspline.rigid_residual_misfit(
        out, *_operator_inputs(problem, res), problem.num_extra,
        empty if noise is None else noise.to(torch.float64).contiguous(),
        empty.view(0, 0) if K is None else K.to(torch.float64).contiguous(),
        empty.view(0, 0) if steps is None else steps.to(torch.float64).contiguous(),
        torch.empty(0, dtype=torch.long) if segment is None else segment.to(torch.long).contiguous(),
    )  # fmt: skip


@torch.no_grad()
def add_block(problem, res, normal=None) -> float:
    """The block's cost ½ Σ ρ(rᵀ W r) at the current estimate; with ``normal`` (a
    :class:`~.normal_equations.BandedNormalEquations`) its linearization is added to it.
    Raises :class:`~.residuals.TimeOutOfRange` like the torch path."""
    empty = torch.empty(0, 0, dtype=torch.float64)
    if normal is not None:
        normal.changed()
    out = (normal.band, normal.B, normal.C, normal.g_knots, normal.g_extra) if normal is not None else (empty,) * 5
    return torch.ops.torchspline.rigid_residual_add(*out, *_operator_inputs(problem, res), normal is not None, empty)


@torch.no_grad()
def residual_values(problem, res, params=None) -> Tensor:
    """r (M, m) of the block at the current estimate (with the parameter values ``params``,
    default the problem's), as :meth:`~.residuals.Residual.residuals` computes them."""
    empty = torch.empty(0, 0, dtype=torch.float64)
    r = torch.empty(len(res), res.dim, dtype=torch.float64)
    torch.ops.torchspline.rigid_residual_add(*(empty,) * 5, *_operator_inputs(problem, res, params), False, r)
    return r
