"""Marginalization for sliding windows: the information of dropped knots kept as a Gaussian prior.

When a window drops its first c knots (:meth:`~torchspline.UniformSpline.pop_front`) it also drops
the measurements before its new start. Forgetting them throws away what they said about the knots
that remain (and about the extra parameters: biases, gravity): the next window then rests on its
own data alone. Marginalizing keeps it. Let x_m be the dropped knots and x_r the variables they
share residuals with — the next k − 1 knots and the extra parameters. The dropped residuals (and
the previous prior) linearized at the current estimate give

    ½ δᵀ H δ + gᵀ δ   over δ = (δ_m, δ_r),

and minimizing over δ_m leaves the Schur complement on x_r,

    H* = H_rr − H_rm H_mm⁻¹ H_mr,    g* = g_r − H_rm H_mm⁻¹ g_m,

which :class:`MarginalPrior` stores as a residual r(x) = r₀ + J e(x) with JᵀJ = H*, Jᵀr₀ = g*
(J from the eigen-decomposition of H*, its numerically null directions dropped) and e(x) the
tangent difference of x_r from its value x̄_r at marginalization (``kind.error`` for the knots, the
space's ``local`` for the parameters).

First estimates: H* and g* stay those of x̄_r, whatever the estimate later does (the consistent
choice of sliding-window estimators: re-linearizing the dropped measurements at new estimates is
impossible, they are gone, and mixing linearization points would let the prior claim information
about directions those measurements never saw). The prior's own residual r₀ + J e(x) is then
differentiated exactly, ∂r/∂δ = J ∂e/∂δ (J_l⁻¹(e) for the knots and rotations, the change of tangent
basis for a sphere parameter), so that the solver's gradient is the gradient of the cost it
evaluates. Using J alone would be wrong for a sphere, whose tangent basis at the current estimate
can be turned against the one at x̄ (by up to 90° where the basis' helper axis switches).
"""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor

from ..splines import SplineKind, UniformSpline
from .normal_equations import BandedNormalEquations
from .parameters import ParameterSpace
from .residuals import Linearization, Residual
from .robust import TrivialLoss
from .solver import Problem


class MarginalPrior(Residual):
    """A Gaussian prior on knots ``first … first + count − 1`` and on named extra parameters.

    Args:
        first: index of the first knot it constrains (in the spline it will be used with).
        knots: (count, *value_shape) the reference values x̄ of those knots, or None for a prior
            on the extra parameters alone (count = 0; e.g. :func:`torchspline.priors.bias_random_walk_prior`).
        parameters: name → reference value of each extra parameter it constrains.
        spaces: name → :class:`~.parameters.ParameterSpace` of each of those parameters.
        jacobian: (m, count·D + E) J over [knot tangents, parameter tangents] in that order.
        residual: (m,) r₀.
        name: a label for logs.
    """

    derivatives = 0
    fixed_weight = True  # its information is not a sensor's noise level (estimate_noise leaves it)
    autograd_jacobians = False  # its Jacobian is the first estimate, not the derivative at the estimate

    def __init__(
        self,
        first: int,
        knots: Tensor | None,
        parameters: dict[str, Tensor],
        spaces: dict[str, ParameterSpace],
        jacobian: Tensor,
        residual: Tensor,
        name: str = "marginal prior",
    ) -> None:
        if knots is None and not parameters:
            raise ValueError(f"{name}: a prior without knots needs at least one parameter")
        self.first = int(first)
        self.reference = None if knots is None else knots.detach().clone()
        self.count = 0 if knots is None else knots.shape[0]
        self.parameter_reference = {n: v.detach().clone() for n, v in parameters.items()}
        self.spaces = dict(spaces)
        self.jacobian, self.r0 = jacobian.detach().clone(), residual.detach().clone()
        self.dim = self.r0.shape[0]
        self.name = name
        self.loss = TrivialLoss()
        self.time_offset = None
        self.num_dropped = 0
        self.times = self.r0.new_zeros(1)  # one "measurement": the whole prior
        self.information = torch.eye(self.dim, dtype=self.r0.dtype, device=self.r0.device).unsqueeze(0)

    def __len__(self) -> int:
        return 1

    def rows(self, index: slice) -> MarginalPrior:
        return self  # one row: nothing to split

    def parameter_names(self):
        return list(self.parameter_reference)

    def parameter_shapes(self):
        return {n: tuple(v.shape) for n, v in self.parameter_reference.items()}

    def check(self, spline: UniformSpline, params: dict[str, Tensor]) -> SplineKind:
        kind = spline.kind
        if spline.num_knots < self.first + max(self.count, spline.order):
            raise ValueError(
                f"{self.name}: it constrains knots {self.first}…{self.first + self.count - 1} and needs a spline of at least "
                f"{self.first + max(self.count, spline.order)} knots, got {spline.num_knots}"
            )
        if self.reference is not None and tuple(self.reference.shape[1:]) != kind.value_shape:
            raise ValueError(f"{self.name}: reference knots {tuple(self.reference.shape)} do not fit a {kind.name} spline")
        missing = set(self.parameter_reference) - set(params)
        if missing:
            raise KeyError(f"{self.name} uses parameters that are not in params: {sorted(missing)}")
        return kind

    def _difference(self, spline: UniformSpline, params: dict[str, Tensor]) -> Tensor:
        """e(x) (count·D + E,): the kept variables' tangent difference from their references."""
        kind = spline.kind
        parts = []
        if self.reference is not None:
            knots = spline.knots[self.first : self.first + self.count]
            parts.append(kind.error(knots, self.reference.to(knots.dtype)).reshape(-1))
        for n, ref in self.parameter_reference.items():
            parts.append(self.spaces[n].local(params[n], ref.to(params[n].dtype)).reshape(-1))
        return torch.cat(parts)

    def residuals(self, spline, params, method="recursive"):
        self.check(spline, params)
        e = self._difference(spline, params)
        return (self.r0.to(e.dtype) + self.jacobian.to(e.dtype) @ e).unsqueeze(0)

    @torch.no_grad()
    def linearize(self, spline, params) -> Linearization:
        r = self.residuals(spline, params)
        kind = spline.kind
        k, D = spline.order, spline.tangent_dim
        blocks = r.new_zeros(1, k, self.dim, D)
        J = self.jacobian.to(r.dtype)
        if self.reference is not None:
            knots = spline.knots[self.first : self.first + self.count]
            de = kind.error_jacobian(kind.error(knots, self.reference.to(knots.dtype)))  # (count, D, D)
            for j in range(self.count):  # the prior spans count ≤ k − 1 knots; later blocks stay zero
                blocks[0, j] = J[:, j * D : (j + 1) * D] @ de[j]
        jac, offset = {}, self.count * D
        for n, ref in self.parameter_reference.items():
            space = self.spaces[n]
            size = space.tangent_dim(ref)
            jac[n] = (J[:, offset : offset + size] @ space.local_jacobian(params[n], ref.to(params[n].dtype)))[None]
            offset += size
        start = torch.tensor([self.first], device=r.device)
        return Linearization(r, start, blocks, jac, self.information.to(r.dtype), parameter_jacobians_in_tangent=True)


def marginalize(problem: Problem, count: int, rcond: float = 1e-12, chunk: int | None = None) -> MarginalPrior:
    """The prior that keeps what ``problem``'s residuals say once knots 0 … count − 1 are dropped.

    ``problem`` holds the spline (before :meth:`~torchspline.UniformSpline.pop_front`) and exactly
    the residuals that will be dropped with those knots (measurements before the new start, and
    the previous prior); none may reach beyond knot count + k − 2. The prior constrains knots
    count … count + k − 2 — knots 0 … k − 2 once the spline has popped ``count`` — and the free
    extra parameters. Raises ValueError for a residual that reaches too far.

    The residuals are linearized in chunks of at most ``chunk`` measurements (None: the problem's
    ``LINEARIZE_CHUNK``)
    and only the rows of H the elimination needs (knots 0 … count + k − 2 and the extras) are
    made dense, so memory is the band and one chunk's Jacobians, not the recording's.
    """
    s = problem.spline
    k, D, E = s.order, problem.knot_dim, problem.num_extra
    if not 1 <= count <= s.num_knots - k:
        raise ValueError(f"can marginalize 1 … {s.num_knots - k} knots of this spline (it must keep k), got {count}")
    kept = k - 1
    reach = count + kept  # knots 0 … reach − 1 are involved

    def checked(blocks):
        for res, lin, extra, weight in blocks:
            last = int(lin.start_index.max()) + lin.knot_jacobian.shape[1] - 1 if len(lin.start_index) else -1
            if not isinstance(res, MarginalPrior) and last >= reach:
                raise ValueError(f"{res.name} reaches knot {last}; the residuals to marginalize must end by knot {reach - 1}")
            yield res, lin, extra, weight

    chunk = problem.LINEARIZE_CHUNK if chunk is None else chunk
    _, normal = problem.assemble(checked(problem.block_linearizations(chunk=chunk)))
    H = _leading_block(normal, reach * D).numpy()  # variables: knots 0 … reach − 1, then the extras
    g = torch.cat((normal.g_knots[: reach * D], normal.g_extra)).numpy()
    dropped = np.arange(count * D)
    kept_index = np.arange(count * D, reach * D + E)
    H_mm = H[np.ix_(dropped, dropped)]
    H_rm = H[np.ix_(kept_index, dropped)]
    # H_mm⁻¹ through its eigen-decomposition: dropped knots the residuals did not determine fully
    # (e.g. yaw without a heading sensor) contribute nothing instead of a division by zero.
    lam, U = np.linalg.eigh(0.5 * (H_mm + H_mm.T))
    good = lam > rcond * max(float(lam.max()), 1e-300)
    H_mm_inv = (U[:, good] / lam[good]) @ U[:, good].T
    H_star = H[np.ix_(kept_index, kept_index)] - H_rm @ H_mm_inv @ H_rm.T
    g_star = g[kept_index] - H_rm @ H_mm_inv @ g[dropped]
    lam, U = np.linalg.eigh(0.5 * (H_star + H_star.T))
    good = lam > rcond * max(float(lam.max()), 1e-300)
    J = np.sqrt(lam[good])[:, None] * U[:, good].T
    r0 = (U[:, good].T @ g_star) / np.sqrt(lam[good])
    dtype = s.dtype
    parameters = {n: problem.parameters[n] for n in problem.free}
    return MarginalPrior(
        first=0,
        knots=s.knots[count:reach],
        parameters=parameters,
        spaces={n: problem.spaces[n] for n in parameters},
        jacobian=torch.from_numpy(J).to(dtype),
        residual=torch.from_numpy(r0).to(dtype),
    )


def _leading_block(normal: BandedNormalEquations, n: int) -> Tensor:
    """H restricted to the first n knot variables and the extras, dense ((n + E)²), from the band
    (``band[i − j, j] = A[i, j]``) — never the whole (N·D + E)² matrix."""
    E, width = normal.E, normal.band.shape[0]
    H = normal.band.new_zeros(n + E, n + E)
    for offset in range(min(width, n)):
        j = torch.arange(n - offset)
        H[j + offset, j] = normal.band[offset, : n - offset]
    H[:n, :n] = H[:n, :n] + torch.tril(H[:n, :n], -1).T
    H[:n, n:] = normal.B[:n]
    H[n:, :n] = normal.B[:n].T
    H[n:, n:] = normal.C
    return H
