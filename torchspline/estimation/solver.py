"""Least-squares problems over a spline's knots plus extra parameters, and their solvers.

:class:`Problem` holds the spline (its knots are the main variables), named extra parameters
(biases, gravity, time offsets, a sensor's lever arm, rotation and intrinsics) and residual blocks.
:func:`solve` runs Levenberg–Marquardt (or Gauss–Newton) on it:

- knots are updated on the manifold with left steps X ← Exp(δ) X (R^d: p ← p + δ), extras by the
  retraction of their space (:mod:`.parameters`: vectors additively, a direction of fixed length on
  its sphere, a rotation by a left step);
- the normal equations are block-banded in the knots and solved by banded Cholesky with the extras
  eliminated by a Schur complement (:mod:`.normal_equations`), never a dense N×N system;
- Jacobians are the analytic O(k) blocks (``jacobians="analytic"``), or come from torch's forward-mode
  autograd (``jacobians="autograd"``, :mod:`.autodiff`) through the recursive or the product-rule
  derivatives (``method``) — the baselines of the simulated experiment;
- robust losses are applied by iteratively reweighted least squares;
- at the solution, the extra parameters' covariance (the inverse of the Schur complement, scaled by
  the a-posteriori variance factor) gives their standard deviations and correlations
  (:class:`ParameterUncertainty`).

Levenberg–Marquardt follows Nielsen's damping update (Madsen, Nielsen & Tingleff, "Methods for
non-linear least squares problems", 2004, §3.2) with Marquardt's diagonal scaling.
"""

from __future__ import annotations

import math
import time
import warnings
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field

import torch
from torch import Tensor

from .. import _validation as V
from ..splines import UniformSpline, check_spline
from . import autodiff, fused
from .normal_equations import BandedNormalEquations, NotPositiveDefinite
from .parameters import SPACES, Euclidean, ParameterSpace
from .residuals import Linearization, Residual, TimeOutOfRange

JACOBIANS = ("analytic", "autograd")
METHODS = ("levenberg-marquardt", "gauss-newton")


class UndeterminedKnotsWarning(UserWarning):
    """Some knots are not determined by the measurements (none touches them, e.g. a grid that
    reaches past the data, or too few to fix all their tangent directions): the uncertainty holds
    them fixed (:attr:`ParameterUncertainty.undetermined_knots`)."""


class EmptyResidualWarning(UserWarning):
    """A residual block of a :class:`Problem` has no usable rows (every measurement was dropped as
    non-finite, or none was given): it constrains nothing."""


class Problem:
    """A spline least-squares problem: minimize ½ Σ ρ(rᵀ W r) over the knots and the free parameters.

    Args:
        spline: an unbatched spline (batch shape ()); its knots are updated in place by the solver.
            A trainable spline's pending step is folded in first (``retract_``).
        residuals: residual blocks (:mod:`.residuals`).
        parameters: name → initial value (e.g. (3,) biases, (1,) time offset, (3, 3) a rotation).
            Every name a residual refers to must be here.
        fixed: names of parameters to hold constant.
        spaces: name → the space a parameter lives on (:mod:`.parameters`): an
            :class:`~.parameters.Euclidean` vector (the default), a :class:`~.parameters.Sphere`
            (a direction of fixed length, 2 tangent variables) or a :class:`~.parameters.Rotation`
            ((3, 3), 3 tangent variables); also by name ("euclidean", "sphere", "rotation").

    A residual block without usable rows (all its measurements non-finite: a sensor that dropped
    out for the whole window) is kept but constrains nothing; the problem warns about each such
    block with an :class:`EmptyResidualWarning`, and when no block has a row at all, :func:`solve`
    returns the initial guess with ``converged = False``.
    """

    def __init__(
        self,
        spline: UniformSpline,
        residuals: Iterable[Residual],
        parameters: dict[str, Tensor] | None = None,
        fixed: Iterable[str] = (),
        spaces: dict[str, ParameterSpace | str] | None = None,
    ) -> None:
        check_spline(spline)
        if spline.batch_shape != ():
            raise ValueError(f"the solver fits one trajectory: the spline's batch shape must be (), got {spline.batch_shape}")
        if spline.device.type == "meta":
            raise ValueError("the spline is on the meta device; the solver needs knots with data")
        self.spline = spline
        self.kind = spline.kind
        if residuals is None or isinstance(residuals, (str, bytes, Residual)):
            raise TypeError(f"residuals must be an iterable of Residual blocks, got {type(residuals).__name__}")
        try:
            self.residuals = list(residuals)
        except TypeError:
            raise TypeError(f"residuals must be an iterable of Residual blocks, got {type(residuals).__name__}") from None
        if not self.residuals:
            raise ValueError("a problem needs at least one residual block")
        for i, res in enumerate(self.residuals):
            if not isinstance(res, Residual):
                raise TypeError(f"residuals[{i}] must be a Residual block, got {type(res).__name__}")
        for i, res in enumerate(self.residuals):
            if len(res) == 0:
                why = (
                    f"all {res.num_dropped} of its measurements were dropped as non-finite" if res.num_dropped else "it has none"
                )
                warnings.warn(
                    EmptyResidualWarning(
                        f"residuals[{i}] ({res.name}) has no usable measurements ({why}): it constrains nothing"
                    ),
                    stacklevel=2,
                )
        if all(len(res) == 0 for res in self.residuals):
            warnings.warn(
                EmptyResidualWarning(
                    "no residual block has a usable measurement: solve() has nothing to fit and returns the initial guess "
                    "(converged = False)"
                ),
                stacklevel=2,
            )
        if parameters is None:
            parameters = {}
        if not isinstance(parameters, dict):
            raise TypeError(f"parameters must be a dict name → initial value, got {type(parameters).__name__}")
        self.spaces = _resolve_spaces(spaces, parameters)
        self.parameters = {}
        for name, value in parameters.items():
            V.reject_meta(value, f"parameter {name!r}")
            if isinstance(value, Tensor) and value.device != spline.device:
                raise ValueError(f"parameter {name!r} (on {value.device}) must be on the spline's device ({spline.device})")
            try:
                value = torch.as_tensor(value, dtype=spline.dtype, device=spline.device)
            except (TypeError, ValueError, RuntimeError) as e:
                raise TypeError(f"parameter {name!r} must be a tensor of real numbers: {e}") from None
            if not bool(torch.isfinite(value).all()):
                raise ValueError(f"parameter {name!r} has non-finite values")
            self.parameters[name] = self.spaces[name].standardize(value.detach().clone(), f"parameter {name!r}")
            self.spaces[name] = self.spaces[name].resolved(self.parameters[name])
        missing = {n for r in self.residuals for n in r.parameter_names()} - set(self.parameters)
        if missing:
            raise ValueError(f"residuals use parameters that were not given: {sorted(missing)}")
        for res in self.residuals:
            res.check_kind(self.kind)
            for name, shape in res.parameter_shapes().items():
                if tuple(self.parameters[name].shape) != shape:
                    raise ValueError(
                        f"{res.name} needs parameter {name!r} of shape {shape}, "
                        f"got {tuple(parameters[name].shape) if isinstance(parameters[name], Tensor) else tuple(self.parameters[name].shape)}"
                    )
        if fixed is None or not isinstance(fixed, Iterable):
            raise TypeError(f"fixed must be an iterable of parameter names, got {type(fixed).__name__}")
        self.fixed = set(fixed)
        unknown = self.fixed - set(self.parameters)
        if unknown:
            raise ValueError(f"fixed names unknown parameters: {sorted(unknown)}")
        self.free = [n for n in self.parameters if n not in self.fixed]
        self.offsets, total = {}, 0
        for name in self.free:
            self.offsets[name] = total
            total += self.spaces[name].tangent_dim(self.parameters[name])
        self.num_extra = total
        with torch.no_grad():
            spline.retract_()

    # Measurements per linearization chunk: memory does not grow with the block (SO(3)×R³, k = 5:
    # 8192 × 3 blocks of 5 × 6 × 6 doubles, 35 MB), while the torch ops per chunk stay few enough
    # (measured on 194 s of BROAD: 1.8 s per linearization at 1024, 1.0–1.1 s from 4096 to 16384).
    LINEARIZE_CHUNK = 8192

    @property
    def knot_dim(self) -> int:
        return self.spline.tangent_dim

    @property
    def num_observations(self) -> int:
        """Σ over the residual blocks of rows × residual size."""
        return sum(len(res) * res.dim for res in self.residuals)

    @property
    def num_variables(self) -> int:
        return self.spline.num_knots * self.knot_dim + self.num_extra

    def _knot_buffers(self) -> list[Tensor]:
        return list(self.spline.buffers())  # the stored knots (the pending step is folded in at construction)

    def state(self) -> list[Tensor]:
        """A copy of every variable (to restore a rejected step)."""
        return [b.clone() for b in self._knot_buffers()] + [p.clone() for p in self.parameters.values()]

    @torch.no_grad()
    def restore(self, state: list[Tensor]) -> None:
        buffers = self._knot_buffers()
        for b, saved in zip(buffers, state):
            b.copy_(saved)
        for p, saved in zip(self.parameters.values(), state[len(buffers) :]):
            p.copy_(saved)

    @torch.no_grad()
    def apply_step(self, h: Tensor) -> None:
        """Knots X ← Exp(δ) X (re-orthonormalized), free parameters θ ← θ + Δ."""
        s, N, D = self.spline, self.spline.num_knots, self.knot_dim
        h = h.to(s.dtype)
        s.apply_knot_step_(h[: N * D].view(N, D))
        for name, offset in self.offsets.items():
            space, p = self.spaces[name], self.parameters[name]
            step = h[N * D + offset : N * D + offset + space.tangent_dim(p)]
            p.copy_(space.project(space.retract(p, step)))

    def parameter_slices(self) -> dict[str, slice]:
        """Where each free parameter's tangent variables sit among the E extra variables."""
        return {n: slice(o, o + self.spaces[n].tangent_dim(self.parameters[n])) for n, o in self.offsets.items()}

    @torch.no_grad()
    def cost(self, method: str = "recursive") -> float:
        """½ Σ ρ(rᵀ W r) over all residual blocks; inf if a time offset moved measurements out of range."""
        try:
            return sum((self._block_cost(res, method) for res in self.residuals), 0.0)
        except TimeOutOfRange:
            return math.inf

    def _block_cost(self, res: Residual, method: str) -> float:
        """½ Σ ρ(rᵀ W r) of one block: natively where :mod:`.fused` takes it, else through its class."""
        if method == "recursive" and self._fused(res):
            return fused.add_block(self, res)
        return float(res.cost(res.residuals(self.spline, self.parameters, method)))

    def _fused(self, res: Residual) -> bool:
        """Whether the native operator evaluates and linearizes this block (:mod:`.fused`)."""
        return fused.applies(self, res) and fused.native_tables_ready(self.spline)

    def residual_costs(self, method: str = "recursive") -> dict[str, float]:
        """The cost of each residual block by name (blocks with the same name are summed)."""
        costs: dict[str, float] = {}
        with torch.no_grad():
            for res in self.residuals:
                costs[res.name] = costs.get(res.name, 0.0) + self._block_cost(res, method)
        return costs

    @torch.no_grad()
    def residual_values(self, res: Residual, parameters: dict[str, Tensor] | None = None) -> Tensor:
        """r (M, m) of one of the blocks at the current estimate (no graph), with ``parameters``
        instead of the problem's where given (e.g. a lever arm set to zero): natively for the blocks
        :mod:`.fused` takes, else through the residual class."""
        params = self.parameters if parameters is None else parameters
        if self._fused(res):
            return fused.residual_values(self, res, params).to(self.spline.dtype)
        return res.residuals(self.spline, params)

    @torch.no_grad()
    def block_linearizations(
        self, jacobians: str = "analytic", method: str = "recursive", chunk: int | None = None, residuals=None
    ):
        """Yield (residual, linearization, extra Jacobian (M, m, E) or None, effective weight
        (M or 1, m, m)) per residual block at the current estimate; the parameter Jacobians are
        w.r.t. the tangent steps and the weight includes the robust loss's reweighting.

        chunk: split blocks into parts of at most this many measurements (each part is yielded on
        its own), so that the Jacobians held at once are bounded by the chunk, not the block.
        residuals: the blocks to linearize (default: all of the problem's).
        """
        if jacobians not in JACOBIANS:
            raise ValueError(f"jacobians must be one of {JACOBIANS}, got {jacobians!r}")
        if jacobians == "analytic" and method != "recursive":
            raise ValueError("analytic Jacobians are the recursive ones; use jacobians='autograd' with method='product'")
        s = self.spline
        blocks = self.residuals if residuals is None else residuals
        parts = (
            (res.rows(slice(i, i + chunk)) for res in blocks for i in range(0, max(len(res), 1), chunk))
            if chunk
            else iter(blocks)
        )
        for res in parts:
            if jacobians == "analytic" or not res.autograd_jacobians:
                lin = res.linearize(s, self.parameters)
            else:  # forward mode through each parameter's retraction: tangent Jacobians directly
                lin = autodiff.linearize(res, s, self.parameters, method, self.spaces)
            if not lin.parameter_jacobians_in_tangent:
                lin.parameter_jacobians = {
                    n: self.spaces[n].tangent_jacobian(self.parameters[n], J) for n, J in lin.parameter_jacobians.items()
                }
            squared = res.squared_norms(lin.residual)
            weight = res.loss.weight(squared)[:, None, None] * lin.information
            extra = None
            if self.num_extra:
                extra = lin.residual.new_zeros(len(lin.residual), res.dim, self.num_extra)
                for name, J in lin.parameter_jacobians.items():
                    if name in self.offsets:
                        o = self.offsets[name]
                        extra[:, :, o : o + J.shape[-1]] = J
            yield res, lin, extra, weight

    @torch.no_grad()
    def linearize(
        self, jacobians: str = "analytic", method: str = "recursive", into: BandedNormalEquations | None = None
    ) -> tuple[float, BandedNormalEquations]:
        """The cost and the (robustly reweighted) normal equations at the current estimate
        (``into``: normal equations of an earlier call, zeroed and refilled instead of allocated).

        Blocks the native operator handles (:mod:`.fused`: analytic recursive Jacobians of the
        rigid-body residuals) are evaluated and added in one call each; the others through
        :meth:`block_linearizations` in chunks of at most :attr:`LINEARIZE_CHUNK` measurements
        (bounded memory; the same sums)."""
        if jacobians not in JACOBIANS:
            raise ValueError(f"jacobians must be one of {JACOBIANS}, got {jacobians!r}")
        analytic = jacobians == "analytic" and method == "recursive"
        native = [res for res in self.residuals if analytic and self._fused(res)]
        rest = [res for res in self.residuals if not (analytic and self._fused(res))]
        blocks = self.block_linearizations(jacobians, method, chunk=self.LINEARIZE_CHUNK, residuals=rest)
        cost, normal = self.assemble(blocks, into=into)
        for res in native:
            cost += fused.add_block(self, res, normal)
        return cost, normal

    @torch.no_grad()
    def assemble(self, blocks, into: BandedNormalEquations | None = None) -> tuple[float, BandedNormalEquations]:
        """The cost and the normal equations from :meth:`block_linearizations` (e.g. kept as a list
        by a caller that needs the blocks too); ``into``: normal equations to zero and refill."""
        s = self.spline
        shape = (s.num_knots, self.knot_dim, s.order, self.num_extra)
        if into is not None and (into.N, into.D, into.k, into.E) == shape and into.band.dtype == torch.float64:
            normal = into
            normal.zero_()
        else:
            normal = BandedNormalEquations(*shape)
        cost = 0.0
        for res, lin, extra, weight in blocks:
            cost += 0.5 * float(res.loss.rho(res.squared_norms(lin.residual)).sum())
            normal.add(lin.start_index, lin.knot_jacobian, lin.residual, weight, extra)
        return cost, normal

    def jacobian_times(self, lin: Linearization, extra: Tensor | None, X: Tensor) -> Tensor:
        """J X (M, m, s) of one block for variables X (num_variables, s)."""
        N, D = self.spline.num_knots, self.knot_dim
        X = X.to(lin.knot_jacobian.dtype)
        k = lin.knot_jacobian.shape[1]
        index = lin.start_index.to(torch.long)[:, None] + torch.arange(k, device=X.device)
        knots = X[: N * D].reshape(N, D, -1)[index]  # (M, k, D, s)
        out = torch.einsum("mkad,mkds->mas", lin.knot_jacobian, knots)
        if extra is not None:
            out = out + extra @ X[N * D :]
        return out


def _resolve_spaces(spaces, parameters: dict) -> dict[str, ParameterSpace]:
    """name → ParameterSpace for every parameter (Euclidean where ``spaces`` says nothing)."""
    if spaces is None:
        spaces = {}
    if not isinstance(spaces, dict):
        raise TypeError(f"spaces must be a dict name → ParameterSpace, got {type(spaces).__name__}")
    unknown = set(spaces) - set(parameters)
    if unknown:
        raise ValueError(f"spaces names unknown parameters: {sorted(unknown)}")
    resolved = {}
    for name in parameters:
        space = spaces.get(name, Euclidean())
        if isinstance(space, str):
            if space not in SPACES:
                raise ValueError(f"unknown space {space!r} for parameter {name!r}; choose one of {sorted(SPACES)}")
            space = SPACES[space]()
        if not isinstance(space, ParameterSpace):
            raise TypeError(f"the space of parameter {name!r} must be a ParameterSpace or a name, got {type(space).__name__}")
        resolved[name] = space
    return resolved


@dataclass
class IterationLog:
    """One solver iteration: the cost after it, its change, the step, the damping used, wall time,
    and how that time split: the damped solve (factorization), the trial cost, the linearization
    at the accepted step. After an accepted step the next trial point is linearized at once (the
    cost comes with the normal equations: one pass over the measurements per accepted step);
    that pass counts as the linearization if the step is accepted, as its cost if not."""

    iteration: int
    cost: float
    cost_change: float
    step_norm: float
    gradient_max: float
    damping: float
    accepted: bool
    seconds: float
    solve_seconds: float = 0.0
    cost_seconds: float = 0.0
    linearize_seconds: float = 0.0


@dataclass
class MisfitCovariance:
    """The misfit-aware ("sandwich") covariance of the free extra parameters over time segments
    (see :func:`misfit_uncertainty`).

    covariance: (E, E) S⁻¹ (Σ_b s_b s_bᵀ) S⁻¹ · n/(n − 1), or None when it is unavailable; rows
        of variables the data cannot determine are inf.
    segments: n, the number of clusters that had rows (time segments, plus one per prior block).
    segment_seconds: the segment length used.
    unavailable: why there is no covariance ("" when there is one).
    kept: (E,) the fraction of each variable's white-noise variance the plain sandwich sees (what
        the fit leaves in the residuals; the covariance is already divided by it), or None.
    """

    covariance: Tensor | None
    segments: int
    segment_seconds: float
    unavailable: str = ""
    kept: Tensor | None = None


@dataclass
class ParameterUncertainty:
    """How well the free extra parameters are determined at the solution (tangent coordinates).

    covariance: (E, E) the extra-parameter block of (JᵀWJ)⁻¹ times ``variance_factor``; rows of
        variables that the data cannot determine are inf.
    variance_factor: σ̂₀² = 2·cost / (observations − variables), the a-posteriori variance of unit
        weight (1 means the information matrices match the actual residual scatter).
    slices: name → its variables among the E.
    misfit: the misfit-aware covariance over time segments (:class:`MisfitCovariance`), or None
        when it was not computed. The formal covariance assumes white residuals with the right
        weights; the misfit one assumes only that segments are independent, so it also covers
        time-correlated noise and model errors that vary from segment to segment.
    undetermined: (N, D) bool, the knot tangent directions the measurements do not determine
        (:meth:`~.normal_equations.BandedNormalEquations.undetermined`: no measurement touches
        them, or their Cholesky pivot is below ``PIVOT_RTOL`` of their diagonal), or None (none).
        Both covariances hold them fixed: they are the covariances of the problem without those
        variables (conditional on their values), and the variance factor does not count them.
    undetermined_knots: the indices of the knots with an undetermined direction (knot n sits at
        t0 + n·dt), in increasing order; () when every knot is determined.
    """

    covariance: Tensor
    variance_factor: float
    slices: dict[str, slice]
    observable: Tensor
    misfit: MisfitCovariance | None = None
    undetermined: Tensor | None = None
    undetermined_knots: tuple[int, ...] = ()

    @property
    def std(self) -> dict[str, Tensor]:
        """name → standard deviations of its tangent variables (inf where not determined)."""
        sd = self.covariance.diagonal().clamp_min(0).sqrt()
        return {name: sd[sl] for name, sl in self.slices.items()}

    @property
    def correlation(self) -> Tensor:
        """(E, E) correlation matrix (NaN in the rows of undetermined variables)."""
        return _correlation(self.covariance)

    @property
    def misfit_covariance(self) -> Tensor | None:
        """(E, E) the misfit-aware covariance, or None (``misfit.unavailable`` says why)."""
        return self.misfit.covariance if self.misfit is not None else None

    @property
    def misfit_std(self) -> dict[str, Tensor]:
        """name → misfit-aware standard deviations of its tangent variables ({} when unavailable)."""
        cov = self.misfit_covariance
        if cov is None:
            return {}
        sd = cov.diagonal().clamp_min(0).sqrt()
        return {name: sd[sl] for name, sl in self.slices.items()}

    @property
    def misfit_correlation(self) -> Tensor | None:
        """(E, E) correlation matrix of the misfit-aware covariance, or None."""
        cov = self.misfit_covariance
        return _correlation(cov) if cov is not None else None

    def unobservable(self) -> list[str]:
        """Names of the parameters that have an undetermined variable."""
        return [name for name, sl in self.slices.items() if not bool(self.observable[sl].all())]


def _correlation(covariance: Tensor) -> Tensor:
    sd = covariance.diagonal().clamp_min(0).sqrt()
    with torch.no_grad():
        return covariance / (sd[:, None] * sd[None, :])


@dataclass
class SolverResult:
    """Outcome of :func:`solve`: costs, the per-iteration log, why it stopped, the time taken, and
    the uncertainty of the extra parameters (None when there are none or ``covariance=False``)."""

    initial_cost: float
    cost: float
    iterations: list[IterationLog] = field(default_factory=list)
    termination: str = ""
    converged: bool = False
    seconds: float = 0.0
    uncertainty: ParameterUncertainty | None = None
    uncertainty_unavailable: str = ""  # why there is no uncertainty although it was asked for
    uncertainty_seconds: float = 0.0  # of ``seconds``: the covariances at the solution

    @property
    def std(self) -> dict[str, Tensor]:
        """name → standard deviations of each free parameter's tangent variables ({} without)."""
        return self.uncertainty.std if self.uncertainty is not None else {}

    @property
    def correlation(self) -> Tensor | None:
        return self.uncertainty.correlation if self.uncertainty is not None else None

    @property
    def misfit_std(self) -> dict[str, Tensor]:
        """name → misfit-aware standard deviations (:meth:`ParameterUncertainty.misfit_std`; {} without)."""
        return self.uncertainty.misfit_std if self.uncertainty is not None else {}

    @property
    def undetermined_knots(self) -> tuple[int, ...]:
        """The knots the uncertainty held fixed as undetermined (:attr:`ParameterUncertainty.
        undetermined_knots`; () without an uncertainty)."""
        return self.uncertainty.undetermined_knots if self.uncertainty is not None else ()

    @property
    def num_iterations(self) -> int:
        """Accepted steps."""
        return sum(1 for it in self.iterations if it.accepted)

    def table(self) -> str:
        """The iteration log as aligned text."""
        lines = [
            f"{'iter':>4} {'cost':>14} {'change':>11} {'|step|':>10} {'|grad|max':>10} {'damping':>9} {'ok':>3} {'s':>7}"
            f" {'solve':>6} {'cost':>6} {'lin.':>6}"
        ]
        for it in self.iterations:
            lines.append(
                f"{it.iteration:4d} {it.cost:14.8g} {it.cost_change:11.3e} {it.step_norm:10.3e} "
                f"{it.gradient_max:10.3e} {it.damping:9.2e} {'y' if it.accepted else 'n':>3} {it.seconds:7.3f}"
                f" {it.solve_seconds:6.3f} {it.cost_seconds:6.3f} {it.linearize_seconds:6.3f}"
            )
        return "\n".join(lines)


def solve(
    problem: Problem,
    method: str = "levenberg-marquardt",
    *,
    jacobians: str = "analytic",
    derivatives: str = "recursive",
    max_iterations: int = 50,
    initial_damping: float = 1e-4,
    function_tolerance: float = 1e-10,
    gradient_tolerance: float = 1e-10,
    step_tolerance: float = 1e-10,
    callback: Callable[[IterationLog], None] | None = None,
    verbose: bool = False,
    covariance: bool = True,
) -> SolverResult:
    """Minimize the problem's cost in place; returns a :class:`SolverResult`.

    Args:
        method: ``"levenberg-marquardt"`` or ``"gauss-newton"`` (undamped, every step taken).
        jacobians: ``"analytic"`` (the O(k) blocks) or ``"autograd"`` (torch forward mode).
        derivatives: ``"recursive"`` or ``"product"``, the spline derivative formulation.
        max_iterations: the most linear solves.
        initial_damping: λ₀ for Levenberg–Marquardt, relative to diag(H).
        function_tolerance: stop when an accepted step lowers the cost by less than this fraction.
        gradient_tolerance: stop when max |Jᵀ W r| is below it.
        step_tolerance: stop when the RMS step per variable is below it.
        callback: called with each :class:`IterationLog` (e.g. to drive a progress bar).
        verbose: print one line per iteration.
        covariance: also compute the extra parameters' :class:`ParameterUncertainty` at the
            solution (``result.uncertainty``, ``result.std``): the formal covariance (one more
            factorization) and the misfit-aware one over time segments (:func:`misfit_uncertainty`,
            ``result.misfit_std``: one more linearization pass). Knots the measurements do not
            determine are held fixed for it, with an :class:`UndeterminedKnotsWarning`
            (``result.undetermined_knots``).

    Stops on the first criterion met, or after ``max_iterations`` (``converged`` is then False).
    A problem none of whose residual blocks has a usable row (all measurements non-finite) is not
    solved: the initial guess stays, ``converged`` is False and ``termination`` says why (the
    :class:`Problem` warned about it with an :class:`EmptyResidualWarning`).
    Raises :class:`~.normal_equations.NotPositiveDefinite` if Gauss–Newton meets a singular system.
    """
    if not isinstance(problem, Problem):
        raise TypeError(f"solve needs a Problem, got {type(problem).__name__}")
    if not isinstance(method, str) or method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, got {method!r}")
    max_iterations = V.check_int(max_iterations, "max_iterations", low=0)
    initial_damping = V.check_positive_real(initial_damping, "initial_damping", allow_zero=True)
    function_tolerance = V.check_positive_real(function_tolerance, "function_tolerance", allow_zero=True)
    gradient_tolerance = V.check_positive_real(gradient_tolerance, "gradient_tolerance", allow_zero=True)
    step_tolerance = V.check_positive_real(step_tolerance, "step_tolerance", allow_zero=True)
    if callback is not None and not callable(callback):
        raise TypeError(f"callback must be callable or None, got {type(callback).__name__}")
    lm = method == "levenberg-marquardt"
    started = time.perf_counter()
    cost, normal = problem.linearize(jacobians, derivatives)
    if not math.isfinite(cost):
        try:
            blocks = [name for name, c in problem.residual_costs(derivatives).items() if not math.isfinite(c)]
        except TimeOutOfRange:
            blocks = []
        where = f" in the blocks {blocks}" if blocks else ""
        raise ValueError(
            f"the initial cost is not finite ({cost}){where}; check the measurements and the initial guess "
            "(e.g. times outside the spline, or camera points behind the camera)"
        )
    result = SolverResult(initial_cost=cost, cost=cost)
    if all(len(res) == 0 for res in problem.residuals):
        result.termination = "no measurements: every residual block is empty (all rows non-finite)"
        result.seconds = time.perf_counter() - started
        return result
    damping, nu = (initial_damping if lm else 0.0), 2.0
    previous_accepted, spare = True, None  # the outcome of the last step; a BandedNormalEquations to refill
    if verbose:
        print(f"initial cost {cost:.8g}, {problem.num_variables} variables")
    for iteration in range(1, max_iterations + 1):
        tic = time.perf_counter()
        g = normal.gradient
        g_max = float(g.abs().max()) if g.numel() else 0.0
        if g_max <= gradient_tolerance:
            result.termination, result.converged = f"gradient below {gradient_tolerance:g}", True
            break
        try:
            h, scale = normal.solve(damping)
        except NotPositiveDefinite:
            if not lm:
                raise
            damping, nu = damping * nu, nu * 2
            log = IterationLog(iteration, cost, 0.0, math.nan, g_max, damping, False, time.perf_counter() - tic)
            result.iterations.append(log)
            if callback:
                callback(log)
            continue
        solved = time.perf_counter()
        step_norm = float(h.norm())
        if step_norm / math.sqrt(h.numel()) <= step_tolerance:
            result.termination, result.converged = f"RMS step below {step_tolerance:g}", True
            break
        saved = problem.state()
        problem.apply_step(h)
        # After an accepted step the next one is likely accepted too: linearize the trial point
        # straight away (its cost comes with it, and no second pass over the measurements follows
        # if it is kept); after a rejection, only its cost. (With autograd Jacobians the trial
        # cost stays the residual classes' own, so that the baselines take the decisions the
        # analytic solver takes: their linearization's cost differs from it in the last bits.)
        stepped = time.perf_counter()
        trial, linearized_trial = None, previous_accepted and jacobians == "analytic"
        if linearized_trial:
            try:
                new_cost, trial = problem.linearize(jacobians, derivatives, into=spare)
            except TimeOutOfRange:
                new_cost = math.inf
        else:
            new_cost = problem.cost(derivatives)
        evaluated = time.perf_counter()
        predicted = 0.5 * float(h @ (damping * scale * h - g))  # L(0) − L(h) of the damped model
        gain = (cost - new_cost) / predicted if predicted > 0 else -1.0
        accepted = (not lm and math.isfinite(new_cost)) or (math.isfinite(new_cost) and gain > 0)
        change = cost - new_cost
        if accepted:
            if lm:
                damping *= max(1 / 3, 1 - (2 * gain - 1) ** 3)
                nu = 2.0
            previous = cost
            if trial is None:
                new_cost, trial = problem.linearize(jacobians, derivatives, into=spare)
            spare, normal, cost = normal, trial, new_cost  # the old sums' buffers serve the next trial
        else:
            if trial is not None:
                spare = trial
            problem.restore(saved)
            if not lm:
                raise ValueError("Gauss–Newton step left the valid time range; use Levenberg–Marquardt")
            damping, nu = damping * nu, nu * 2
        previous_accepted = accepted
        done = time.perf_counter()
        log = IterationLog(
            iteration,
            cost,
            change,
            step_norm,
            g_max,
            damping,
            accepted,
            done - tic,
            solved - tic,
            # cost: applying the step and its trial cost (a rejected trial linearization counts
            # as that); linearize: the normal equations at an accepted step
            stepped - solved + (0.0 if linearized_trial and accepted else evaluated - stepped),
            (done - evaluated if accepted else 0.0) + (evaluated - stepped if linearized_trial and accepted else 0.0),
        )
        result.iterations.append(log)
        if callback:
            callback(log)
        if verbose:
            print(
                f"iter {iteration:3d}  cost {cost:.8g}  change {change:.3e}  |step| {step_norm:.3e}  "
                f"damping {damping:.2e}  {'accepted' if accepted else 'rejected'}  {log.seconds:.3f} s"
            )
        if accepted and abs(change) <= function_tolerance * max(previous, 1e-300):
            result.termination, result.converged = f"relative cost change below {function_tolerance:g}", True
            break
    else:
        result.termination = f"reached max_iterations = {max_iterations}"
    result.cost = cost
    if covariance and problem.num_extra:
        tic = time.perf_counter()
        try:
            result.uncertainty = parameter_uncertainty(problem, normal, cost)
        except NotPositiveDefinite as error:
            result.uncertainty_unavailable = f"the normal equations at the solution cannot be inverted ({error})"
        result.uncertainty_seconds = time.perf_counter() - tic
    result.seconds = time.perf_counter() - started
    return result


def parameter_uncertainty(
    problem: Problem, normal: BandedNormalEquations, cost: float, *, misfit: bool = True, segment: float | None = None
) -> ParameterUncertainty:
    """The :class:`ParameterUncertainty` of the problem's free extra parameters from the normal
    equations at the solution.

    Knot tangent directions the measurements do not determine (no measurement touches them, e.g.
    knots of a grid that reaches past the data, or their pivot in the banded Cholesky is below
    ``PIVOT_RTOL`` of their diagonal) are held fixed: the covariances are those of the problem
    without them, the variance factor's redundancy does not count them, and they are reported
    (``undetermined``, ``undetermined_knots``) with an :class:`UndeterminedKnotsWarning` that names
    the knots and their times. Raises :class:`NotPositiveDefinite` only if no knot direction at all
    is determined.

    misfit: also compute the misfit-aware covariance (:func:`misfit_uncertainty`, one more
    linearization pass over the residuals, in chunks); segment: its segment length in seconds
    (None: the default there).
    """
    cov, observable = normal.extra_covariance()
    undetermined = normal.undetermined()  # (N, D), of the factorization extra_covariance used
    held = int(undetermined.sum())
    knots = tuple(undetermined.any(dim=1).nonzero().flatten().tolist())
    if knots:
        _warn_undetermined(problem.spline, knots, held)
    redundancy = problem.num_observations - (problem.num_variables - held)
    factor = 2 * cost / redundancy if redundancy > 0 else math.nan
    scaled = cov * factor if math.isfinite(factor) else cov
    sandwich = misfit_uncertainty(problem, normal, segment, extra_covariance=(cov, observable)) if misfit else None
    return ParameterUncertainty(
        scaled, factor, problem.parameter_slices(), observable, sandwich, undetermined if knots else None, knots
    )


def _warn_undetermined(spline: UniformSpline, knots: tuple[int, ...], held: int) -> None:
    """The :class:`UndeterminedKnotsWarning` naming the knots (the first 10) and their times."""
    shown = knots[:10]
    more = f" and {len(knots) - len(shown)} more" if len(knots) > len(shown) else ""
    times = ", ".join(f"{spline.t0 + n * spline.dt:.6g}" for n in shown)
    # Knot n weighs on the segments n − k + 1 … n: the times it acts on, within the valid range.
    low = spline.t0 + max(0, knots[0] - spline.order + 1) * spline.dt
    high = min(spline.t_max, spline.t0 + (knots[-1] + 1) * spline.dt)
    warnings.warn(
        UndeterminedKnotsWarning(
            f"{len(knots)} of the {spline.num_knots} knots are not determined by the measurements ({held} tangent "
            f"directions): knots {list(shown)}{more} at t = [{times}{' …' if more else ''}] s (knot n at t0 + n·dt), "
            f"acting on t in [{low:.6g}, {high:.6g}] s of the valid range [{spline.t0:.6g}, {spline.t_max:.6g}] s. "
            "No measurement touches them (a grid reaching past the data?) or too few to fix them; the uncertainty "
            "holds them fixed, so the std are conditional on their values"
        ),
        stacklevel=3,
    )


def indexed_block_linearizations(
    problem: Problem, jacobians: str = "analytic", method: str = "recursive", chunk: int | None = None
):
    """:meth:`Problem.block_linearizations` with the index of the residual block each part comes
    from: yields (index, part, linearization, extra Jacobian, effective weight), the parts of one
    block in order. For per-block sums over a linearization in chunks (bounded memory)."""
    for index, res in enumerate(problem.residuals):
        for part, lin, extra, weight in problem.block_linearizations(jacobians, method, chunk=chunk, residuals=[res]):
            yield index, part, lin, extra, weight


# Misfit-aware covariance: the default segment length, and the fewest segments it is given for. A
# second is longer than the correlation time of what a spline with knots of a few tens of
# milliseconds leaves in IMU and motion-capture residuals (vibration, the knot spacing), and short
# enough that a minute of data has 60 segments; on recordings shorter than MISFIT_SEGMENTS_WANTED
# seconds the default shrinks so that there are still that many.
MISFIT_SEGMENT_SECONDS = 1.0
MISFIT_SEGMENTS_WANTED = 20
MISFIT_MIN_SEGMENTS = 10
# White-noise probes that calibrate the sandwich for what the fit absorbs: the relative error of
# that calibration is about √(2 / (probes · segments)), so by default as many probes as keep it at
# MISFIT_CALIBRATION_ERROR (16 for 20 segments: 8% there; 4 from 200 segments on, where the
# probes' cost — two passes over every measurement each — would otherwise dominate).
MISFIT_CALIBRATION_ERROR = 0.05
MISFIT_PROBES = (4, 16)  # the fewest and the most


def default_probes(segments: int) -> int:
    """The probes of the misfit calibration for ``segments`` segments (see MISFIT_CALIBRATION_ERROR)."""
    wanted = math.ceil(2 / (MISFIT_CALIBRATION_ERROR**2 * max(segments, 1)))
    return max(MISFIT_PROBES[0], min(MISFIT_PROBES[1], wanted))


def _misfit_parts(problem: Problem, chunk: int):
    """(number, part, native) over the problem's blocks in chunks of at most ``chunk`` rows, in
    the order (and with the numbering) of the chunked linearization; ``native``: the part is
    linearized by the fused native kernels (:mod:`.fused`), else by the residual classes. Empty
    blocks are left out."""
    number = 0
    for res in problem.residuals:
        native = problem._fused(res)
        for i in range(0, max(len(res), 1), chunk):
            part = res.rows(slice(i, i + chunk))
            if len(part):
                yield number, part, native
            number += 1


def _segment_index(times: Tensor, t_first: float, segment: float, count: int) -> Tensor:
    return ((times.to(torch.float64) - t_first) / segment).floor().to(torch.long).clamp_(0, count - 1)


def _white_weighted_noise(weight: Tensor, M: int, probes: int, generator: torch.Generator) -> Tensor:
    """u = W e for probes e ~ N(0, W⁻¹), drawn as u = V Λ^½ z (W = V Λ Vᵀ, z standard normal) so
    that a singular (semi-definite) information needs no inverse: (M, m, probes)."""
    lam, V = torch.linalg.eigh(weight.to(torch.float64))
    root = V * lam.clamp_min(0).sqrt().unsqueeze(-2)  # (M or 1, m, m)
    z = torch.randn(M, weight.shape[-1], probes, generator=generator, dtype=torch.float64)
    return root @ z


@torch.no_grad()
def misfit_uncertainty(
    problem: Problem,
    normal: BandedNormalEquations | None = None,
    segment: float | None = None,
    *,
    chunk: int | None = None,
    probes: int | None = None,
    seed: int = 0,
    extra_covariance: tuple[Tensor, Tensor] | None = None,
    min_segments: int = MISFIT_MIN_SEGMENTS,
) -> MisfitCovariance:
    """The misfit-aware ("cluster-robust" or sandwich) covariance of the free extra parameters.

    With the knots eliminated, residual i's reduced Jacobian w.r.t. the E extras is

        J̃_i = J_θ,i − J_knot,i K,   K = A⁻¹ B   (N·D, E),

    A the banded knot block of JᵀWJ and B the knot–extra border, so that Σ_i J̃_iᵀ W_i J̃_i = S, the
    Schur complement C − Bᵀ A⁻¹ B. Each time segment b (``segment`` seconds of measurement
    stamps, every residual block together, so that the gyroscope, accelerometer and motion capture
    of one instant share a segment) has the reduced score s_b = Σ_{i∈b} J̃_iᵀ W_i r_i (E,), W_i the
    effective (robustly reweighted) weight, and the sandwich is

        V = S⁻¹ (Σ_b s_b s_bᵀ) S⁻¹ · n / (n − 1)

    over the n segments with rows. A block whose information is not a sensor's (a prior:
    ``fixed_weight``, e.g. a :class:`~.marginalization.MarginalPrior`) has no times; each such block
    is a cluster of its own.

    Calibration for what the fit absorbs: the scores use the residuals r, not the unknown errors,
    and the knots near a segment fit part of that segment's error away (with 1 s segments the
    knots' support crosses a segment boundary on every segment), so even for white noise with the
    right weights E[V] is below S⁻¹ — by half in the tests' SO(3) gyroscope problem. ``probes``
    simulated white-noise errors (u = W e, e ~ N(0, W⁻¹) with the effective weights) are put
    through the same fit (r* = e − J H⁻¹ Jᵀ W e) and the same sandwich; their mean V* estimates E[V]
    under white noise, and each variable's c_j = V*_jj / (S⁻¹)_jj (``kept``) is the fraction of its
    white-noise variance the sandwich sees. The result is V scaled to D^-½ V D^-½, D = diag(c): equal
    to S⁻¹ in expectation for white noise (the formal covariance without the variance factor),
    larger where the residuals are correlated in time or the model is wrong in a way that differs
    from segment to segment. (Like the bias-reduced sandwich of Bell & McCaffrey, "Bias reduction
    in standard errors for linear regression with multi-stage samples", Survey Methodology 2002,
    which makes it unbiased under a white working model, but one factor per variable instead of a
    per-cluster correction, which would need blocks of H⁻¹ around every segment.)

    What it assumes: the residuals of different segments are independent (segments longer than
    the residuals' correlation time) and many segments (the meat Σ s sᵀ is estimated from n of
    them: the std have a relative sampling error of about 1/√(2n), and the E × E matrix has rank at
    most n − 1). What it cannot see: an error common to every segment (e.g. a wrong constant
    scale the fit absorbs into a parameter) shifts the estimate without scattering the scores.

    Args:
        problem: at the solution (the sandwich is the covariance of the estimator where the
            reduced gradient Σ_b s_b vanishes).
        normal: its normal equations there (None: linearized here, one more pass).
        segment: seconds per segment, > 0; None: ``MISFIT_SEGMENT_SECONDS``, or the span /
            ``MISFIT_SEGMENTS_WANTED`` where that is shorter.
        chunk: measurements per linearization chunk (None: ``Problem.LINEARIZE_CHUNK``); the
            memory held is the chunk's Jacobians, K and the probes' (N·D + E, probes) solutions,
            never the whole recording's Jacobians.
        probes: white-noise probes of the calibration (0: none, c = 1, the plain sandwich; None:
            :func:`default_probes` of the segment count). With probes, two linearization passes;
            without, one.
        seed: of the probes (the result is deterministic for a given seed and chunk).
        extra_covariance: (S⁻¹, observable) as :meth:`~.normal_equations.BandedNormalEquations.
            extra_covariance` returns them, when already computed.
        min_segments: with fewer segments the covariance is not given (``unavailable`` says why).

    Returns a :class:`MisfitCovariance`. Raises ValueError for a segment that is not a positive
    finite number or makes more segments than observations, :class:`NotPositiveDefinite` if no
    knot direction is determined. Knot directions the data do not determine are held fixed, as in
    :func:`parameter_uncertainty` (``normal.undetermined()`` says which): K is 0 in their rows, and
    the probes' fit does not move them.
    """
    if not isinstance(problem, Problem):
        raise TypeError(f"misfit_uncertainty needs a Problem, got {type(problem).__name__}")
    if segment is not None:
        segment = V.check_positive_real(segment, "segment")
    min_segments = V.check_int(min_segments, "min_segments", low=2)
    if probes is not None:
        probes = V.check_int(probes, "probes", low=0)
    seed = V.check_int(seed, "seed")
    chunk = problem.LINEARIZE_CHUNK if chunk is None else V.check_int(chunk, "chunk", low=1)
    if chunk is None:  # a problem linearized in whole blocks
        chunk = max([len(res) for res in problem.residuals] + [1])
    if normal is None:
        _, normal = problem.linearize()
    E, D = problem.num_extra, problem.knot_dim
    f64 = torch.float64
    stamped = [res.times for res in problem.residuals if not res.fixed_weight and len(res)]
    if not stamped:
        return MisfitCovariance(None, 0, math.nan, "no residual block has timed measurements")
    t_first = min(float(t.min()) for t in stamped)
    span = max(float(t.max()) for t in stamped) - t_first
    if segment is None:
        segment = min(MISFIT_SEGMENT_SECONDS, span / MISFIT_SEGMENTS_WANTED)
    if E == 0:
        return MisfitCovariance(torch.zeros(0, 0, dtype=f64), 0, segment, kept=torch.zeros(0, dtype=f64))
    if segment <= 0:  # every measurement at one instant
        return MisfitCovariance(None, 1, segment, "all measurements are at one time: no segments to compare")
    # Segments [t_first + b·segment, t_first + (b + 1)·segment); the last one also takes the last
    # stamp (a span of exactly 20 segments makes 20, not 21 with one row in the last).
    count = max(1, math.ceil(span / segment * (1 - 1e-12)))
    if count > max(problem.num_observations, 1):
        raise ValueError(f"segment = {segment:g} s makes {count} segments, more than the {problem.num_observations} observations")
    if probes is None:
        probes = default_probes(count)
    if extra_covariance is None:
        extra_covariance = normal.extra_covariance()
    cov, observable = extra_covariance
    # K = A⁻¹ B: how the knots' optimum moves with each extra variable.
    solve_knots = normal.undamped_knot_solver()
    K = torch.from_numpy(solve_knots.backward(normal.border_forward()))  # (N·D, E): L⁻ᵀ (L⁻¹ B)
    both = observable[:, None] & observable[None, :]
    # The pseudo-inverse S⁺ on the determined directions (the undetermined ones are inf in cov and
    # stay so): the sandwich has the same null space as the formal covariance.
    bread = torch.where(both, cov, torch.zeros((), dtype=cov.dtype)).to(f64)
    n_knot = problem.spline.num_knots * D

    def probe_generator(part_number: int) -> torch.Generator:
        return torch.Generator().manual_seed(seed * 1_000_003 + part_number)  # the same u in both passes

    solved = None
    if probes:  # pass 1: g* = Jᵀ u of every probe, then h* = H⁻¹ g*
        g = torch.zeros(n_knot + E, probes, dtype=f64)
        for number, part, native in _misfit_parts(problem, chunk):
            if native:
                noise = _white_weighted_noise(part.information, len(part), probes, probe_generator(number))
                fused.misfit_pass(problem, part, g, noise)
                continue
            for _, lin, extra, weight in problem.block_linearizations(residuals=[part]):
                M = len(lin.residual)
                _, k, m, _ = lin.knot_jacobian.shape
                u = _white_weighted_noise(weight, M, probes, probe_generator(number))
                J = lin.knot_jacobian.to(f64).permute(0, 2, 1, 3).reshape(M, m, k * D)
                columns = lin.start_index.to(torch.long)[:, None] * D + torch.arange(k * D)
                g.index_add_(0, columns.reshape(-1), (J.transpose(1, 2) @ u).reshape(-1, probes))
                g[n_knot:] += torch.einsum("mae,mas->es", extra.to(f64), u)
        # h* = H⁻¹ g* by the same elimination, with S⁺ (an undetermined extra gets no step).
        steps = bread @ (g[n_knot:] - K.T @ g[:n_knot])
        solved = torch.cat((torch.from_numpy(solve_knots(g[:n_knot].numpy())) - K @ steps, steps))  # (N·D + E, probes)

    # Pass 2: the scores of the residuals (and of the probes' residuals r* = e − J h*) per segment.
    scores = torch.zeros(count, E, 1 + probes, dtype=f64)
    rows = torch.zeros(count, dtype=torch.long)
    priors: list[Tensor] = []
    for number, part, native in _misfit_parts(problem, chunk):
        if native:
            which = _segment_index(part.times, t_first, segment, count)
            probe_noise = _white_weighted_noise(part.information, len(part), probes, probe_generator(number)) if probes else None
            fused.misfit_pass(problem, part, scores, probe_noise, K=K, steps=solved, segment=which)
            rows += torch.bincount(which, minlength=count)
            continue
        for _, lin, extra, weight in problem.block_linearizations(residuals=[part]):
            M = len(lin.residual)
            _, k, m, _ = lin.knot_jacobian.shape
            J = lin.knot_jacobian.to(f64).permute(0, 2, 1, 3).reshape(M, m, k * D)  # columns: knot-major
            columns = lin.start_index.to(torch.long)[:, None] * D + torch.arange(k * D)  # (M, kD)
            reduced = extra.to(f64) - J @ K[columns]  # J̃ (M, m, E)
            W = weight.to(f64)
            weighted = W @ lin.residual.to(f64).unsqueeze(-1)  # W r (M, m, 1)
            if solved is not None:  # with probes
                u = _white_weighted_noise(weight, M, probes, probe_generator(number))
                weighted = torch.cat((weighted, u - W @ problem.jacobian_times(lin, extra, solved)), dim=-1)
            score = reduced.transpose(1, 2) @ weighted  # (M, E, 1 + probes)
            if part.fixed_weight:
                priors.append(score.sum(0))
                continue
            which = _segment_index(part.times, t_first, segment, count)
            scores.index_add_(0, which, score)
            rows += torch.bincount(which, minlength=count)
    clusters = scores[rows > 0]
    if priors:
        clusters = torch.cat((clusters, torch.stack(priors)))
    n = len(clusters)
    if n < min_segments:
        return MisfitCovariance(
            None, n, segment, f"only {n} segments of {segment:.3g} s (at least {min_segments} are needed; pass a shorter segment)"
        )
    spread = bread @ clusters.permute(2, 1, 0)  # (1 + probes, E, n): S⁻¹ s_b per segment
    sandwich = spread[0] @ spread[0].T * (n / (n - 1))
    kept = torch.ones(E, dtype=f64)
    if probes:
        white = torch.einsum("pen,pen->e", spread[1:], spread[1:]) / probes * (n / (n - 1))
        kept = torch.where(observable, white / bread.diagonal().where(observable, torch.ones((), dtype=f64)), kept)
        scale = kept.clamp_min(1e-12).rsqrt()
        sandwich = scale[:, None] * sandwich * scale[None, :]
    sandwich = 0.5 * (sandwich + sandwich.T)
    sandwich[~observable, :] = math.inf
    sandwich[:, ~observable] = math.inf
    return MisfitCovariance(sandwich, n, segment, kept=kept)
