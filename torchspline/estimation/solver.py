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
        total = 0.0
        try:
            for res in self.residuals:
                if method == "recursive" and self._fused(res):
                    total += fused.add_block(self, res)
                else:
                    total += float(res.cost(res.residuals(self.spline, self.parameters, method)))
        except TimeOutOfRange:
            return math.inf
        return total

    def _fused(self, res: Residual) -> bool:
        """Whether the native operator evaluates and linearizes this block (:mod:`.fused`)."""
        return fused.applies(self, res) and fused.native_tables_ready(self.spline)

    def residual_costs(self, method: str = "recursive") -> dict[str, float]:
        """The cost of each residual block by name (blocks with the same name are summed)."""
        costs: dict[str, float] = {}
        with torch.no_grad():
            for res in self.residuals:
                costs[res.name] = costs.get(res.name, 0.0) + float(res.cost(res.residuals(self.spline, self.parameters, method)))
        return costs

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
    def linearize(self, jacobians: str = "analytic", method: str = "recursive") -> tuple[float, BandedNormalEquations]:
        """The cost and the (robustly reweighted) normal equations at the current estimate.

        Blocks the native operator handles (:mod:`.fused`: analytic recursive Jacobians of the
        rigid-body residuals) are evaluated and added in one call each; the others through
        :meth:`block_linearizations` in chunks of at most :attr:`LINEARIZE_CHUNK` measurements
        (bounded memory; the same sums)."""
        if jacobians not in JACOBIANS:
            raise ValueError(f"jacobians must be one of {JACOBIANS}, got {jacobians!r}")
        native = [res for res in self.residuals if jacobians == "analytic" and method == "recursive" and self._fused(res)]
        rest = [res for res in self.residuals if not any(res is n for n in native)]
        cost, normal = self.assemble(self.block_linearizations(jacobians, method, chunk=self.LINEARIZE_CHUNK, residuals=rest))
        for res in native:
            cost += fused.add_block(self, res, normal)
        return cost, normal

    @torch.no_grad()
    def assemble(self, blocks) -> tuple[float, BandedNormalEquations]:
        """The cost and the normal equations from :meth:`block_linearizations` (e.g. kept as a list
        by a caller that needs the blocks too)."""
        s = self.spline
        normal = BandedNormalEquations(s.num_knots, self.knot_dim, s.order, self.num_extra)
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
    at the accepted step."""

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
class ParameterUncertainty:
    """How well the free extra parameters are determined at the solution (tangent coordinates).

    covariance: (E, E) the extra-parameter block of (JᵀWJ)⁻¹ times ``variance_factor``; rows of
        variables that the data cannot determine are inf.
    variance_factor: σ̂₀² = 2·cost / (observations − variables), the a-posteriori variance of unit
        weight (1 means the information matrices match the actual residual scatter).
    slices: name → its variables among the E.
    """

    covariance: Tensor
    variance_factor: float
    slices: dict[str, slice]
    observable: Tensor

    @property
    def std(self) -> dict[str, Tensor]:
        """name → standard deviations of its tangent variables (inf where not determined)."""
        sd = self.covariance.diagonal().clamp_min(0).sqrt()
        return {name: sd[sl] for name, sl in self.slices.items()}

    @property
    def correlation(self) -> Tensor:
        """(E, E) correlation matrix (NaN in the rows of undetermined variables)."""
        sd = self.covariance.diagonal().clamp_min(0).sqrt()
        with torch.no_grad():
            return self.covariance / (sd[:, None] * sd[None, :])

    def unobservable(self) -> list[str]:
        """Names of the parameters that have an undetermined variable."""
        return [name for name, sl in self.slices.items() if not bool(self.observable[sl].all())]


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

    @property
    def std(self) -> dict[str, Tensor]:
        """name → standard deviations of each free parameter's tangent variables ({} without)."""
        return self.uncertainty.std if self.uncertainty is not None else {}

    @property
    def correlation(self) -> Tensor | None:
        return self.uncertainty.correlation if self.uncertainty is not None else None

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
            solution (one more factorization; ``result.uncertainty``, ``result.std``).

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
            previous, cost = cost, new_cost
            cost_check, normal = problem.linearize(jacobians, derivatives)
            cost = cost_check
        else:
            problem.restore(saved)
            if not lm:
                raise ValueError("Gauss–Newton step left the valid time range; use Levenberg–Marquardt")
            damping, nu = damping * nu, nu * 2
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
            evaluated - solved,
            done - evaluated,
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
        try:
            result.uncertainty = parameter_uncertainty(problem, normal, cost)
        except NotPositiveDefinite as error:
            result.uncertainty_unavailable = f"the knots are not all determined by the measurements ({error})"
    result.seconds = time.perf_counter() - started
    return result


def parameter_uncertainty(problem: Problem, normal: BandedNormalEquations, cost: float) -> ParameterUncertainty:
    """The :class:`ParameterUncertainty` of the problem's free extra parameters from the normal
    equations at the solution. Raises :class:`NotPositiveDefinite` if the knots themselves are not
    all determined (their block of JᵀWJ is singular: knots without measurements)."""
    cov, observable = normal.extra_covariance()
    redundancy = problem.num_observations - problem.num_variables
    factor = 2 * cost / redundancy if redundancy > 0 else math.nan
    scaled = cov * factor if math.isfinite(factor) else cov
    return ParameterUncertainty(scaled, factor, problem.parameter_slices(), observable)
