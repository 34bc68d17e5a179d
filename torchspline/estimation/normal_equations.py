"""Block-banded normal equations of a spline least-squares problem, solved by banded Cholesky.

Each residual touches k consecutive knots of tangent size D, so the knot block A of the
Gauss–Newton matrix H = Σ Jᵀ W J is banded with lower bandwidth kD − 1: it is stored in LAPACK's
lower band layout (``band[i − j, j] = A[i, j]``, shape (kD, N·D)) and factorized with
``scipy.linalg.cholesky_banded`` in O(N (kD)²) — never as a dense (N·D)² matrix. The E extra
parameters (biases, gravity, time offsets) couple to every knot; they form a dense border

    H = [[A, B], [Bᵀ, C]],   A (ND × ND) banded,  B (ND × E),  C (E × E),

which is eliminated by the Schur complement S = C − Bᵀ A⁻¹ B (E × E, small).

Accumulation: with the native kernels (``ts.get_kernels() == "native"``, built) a residual block
is added by the C++ operator ``torch.ops.torchspline.normal_add`` (torchspline/csrc/normal_equations.cpp):
per residual only the products it needs, summed per segment before they touch the band, for the
columns that are not structurally zero (e.g. a gyroscope on an SO(3)×R³ spline touches only the
rotation tangents) — no (M, kD, kD) intermediate. Otherwise, and as its test oracle, the torch
path forms each residual's dense kD × kD block and scatters it with ``index_add_``.

Undetermined knots: in the damped solves of Levenberg–Marquardt the damping determines what the
data do not, but the undamped factorization behind the covariances
(:meth:`BandedNormalEquations.undamped_knot_solver`) would fail on a knot that no measurement
touches (a grid that reaches past the data) and lose every std with it. It holds such knot
tangent directions fixed instead: a column whose diagonal is zero (or below ``UNTOUCHED_RTOL`` of
the largest diagonal of the same tangent coordinate: touched only by rounding), or whose Cholesky
pivot falls below ``PIVOT_RTOL`` of its diagonal (it adds nothing the earlier columns do not
already fix), has its row and column of A replaced by the identity's and its rows of B and of
every right-hand side zeroed. That is the factorization of A with those variables removed: what
follows (the Schur complement, the covariances, H⁻¹ X) is that of the problem with them held at
their values. The same loop runs over either factorization (the native one or LAPACK's ``pbtrf``),
so both exclude the same directions.
"""

from __future__ import annotations

import numpy as np
import scipy.linalg
import torch
from torch import Tensor

from .._validation import check_int
from ..splines import _native, kernels


class NotPositiveDefinite(RuntimeError):
    """The (damped) normal equations could not be factorized: the problem is not observable enough."""


# A knot tangent direction is held fixed by the undamped factorization (see the module docstring)
# when its Cholesky pivot is below PIVOT_RTOL times its diagonal: its std would exceed 10⁵ times
# the one its own measurements alone give (the same order as extra_covariance's rcond), and below
# that the pivot is mostly the rounding of the elimination. UNTOUCHED_RTOL: a diagonal below it
# times the largest of the same tangent coordinate is rounding, not a measurement (a Jacobian
# that should be exactly zero, e.g. at a basis function's end, is ~1e-16 of the others, so its
# square ~1e-32).
PIVOT_RTOL = 1e-10
UNTOUCHED_RTOL = 1e-24


class _KnotSolver:
    """A factorized knot block A = L Lᵀ: ``solver(Y)`` = A⁻¹ Y, ``forward(Y)`` = L⁻¹ Y and
    ``backward(Y)`` = L⁻ᵀ Y for Y (N·D, s) numpy arrays; the factor is the native operator's
    (``native`` True: a tensor in its column layout) or LAPACK's lower band (a numpy array).

    ``excluded`` (N·D,) bool or None: variables held fixed (their rows and columns of A were
    replaced by the identity's before the factorization); every product zeroes their rows of Y
    first, so that they get 0 in every result, as if they had been removed from the system."""

    def __init__(self, factor, native: bool, excluded: np.ndarray | None = None) -> None:
        self.factor, self.native = factor, native
        self.excluded = excluded if excluded is not None and excluded.any() else None

    def _held(self, Y: np.ndarray) -> np.ndarray:
        if self.excluded is None:
            return Y
        Y = np.array(Y, dtype=np.float64, copy=True)
        Y[self.excluded] = 0.0
        return Y

    def _native_solve(self, Y: np.ndarray, passes: int) -> np.ndarray:
        rhs = torch.from_numpy(np.ascontiguousarray(Y, dtype=np.float64))
        return torch.ops.torchspline.band_cholesky_solve(self.factor, rhs, passes).numpy()

    def __call__(self, Y: np.ndarray) -> np.ndarray:
        Y = self._held(Y)
        if self.native:
            return self._native_solve(Y, 3)
        return scipy.linalg.cho_solve_banded((self.factor, True), Y, check_finite=False)

    def forward(self, Y: np.ndarray) -> np.ndarray:
        Y = self._held(Y)
        if self.native:
            return self._native_solve(Y, 1)
        # solve_banded's layout ab[u + i − j, j] = L[i, j] with u = 0 is LAPACK's lower band layout.
        return scipy.linalg.solve_banded((self.factor.shape[0] - 1, 0), self.factor, Y, check_finite=False)

    def backward(self, Y: np.ndarray) -> np.ndarray:
        Y = self._held(Y)
        if self.native:
            return self._native_solve(Y, 2)
        return scipy.linalg.solve_banded((0, self.factor.shape[0] - 1), self._upper(), Y, check_finite=False)

    def _upper(self) -> np.ndarray:
        """Lᵀ in solve_banded's layout (l = 0, u = kd): ab[kd + i − j, j] = Lᵀ[i, j] = L[j, i]."""
        L = self.factor
        kd, n = L.shape[0] - 1, L.shape[1]
        U = np.zeros_like(L)
        for o in range(kd + 1):  # L[j + o, j] = L[o, j] sits at Lᵀ[j, j + o]: row kd − o, column j + o
            U[kd - o, o:] = L[o, : n - o]
        return U


class BandedNormalEquations:
    """Accumulates Jᵀ W J and Jᵀ W r from residual blocks, then solves (H + λ·diag) h = −g.

    Args:
        num_knots: N ≥ 1. knot_dim: D ≥ 1 (the knot tangent size). order: k ≥ 1. num_extra: E ≥ 0.
        Other values raise ValueError (a non-integer: TypeError).
    """

    def __init__(self, num_knots: int, knot_dim: int, order: int, num_extra: int, dtype: torch.dtype = torch.float64) -> None:
        num_knots, knot_dim, order = (
            check_int(v, name, 1) for v, name in ((num_knots, "num_knots"), (knot_dim, "knot_dim"), (order, "order"))
        )
        num_extra = check_int(num_extra, "num_extra", 0)
        self.N, self.D, self.k, self.E = num_knots, knot_dim, order, num_extra
        n, w = num_knots * knot_dim, order * knot_dim
        self.band = torch.zeros(w, n, dtype=dtype)
        self.B = torch.zeros(n, num_extra, dtype=dtype)
        self.C = torch.zeros(num_extra, num_extra, dtype=dtype)
        self.g_knots = torch.zeros(n, dtype=dtype)
        self.g_extra = torch.zeros(num_extra, dtype=dtype)
        # Lower-triangle entries (a ≥ b) of one residual's (kD × kD) local block, as band positions.
        a, b = torch.tril_indices(w, w)
        self._local = a * w + b  # index into the flattened local block
        self._undamped: _KnotSolver | None = None  # the undamped knot block's solver, once factorized
        self._border: np.ndarray | None = None  # L⁻¹ B of that factorization (border_forward)
        self._band_offset = (a - b) * n + b  # position in band.view(-1) for a window starting at 0

    def add(
        self, start: Tensor, knot_jacobian: Tensor, residual: Tensor, weight: Tensor, extra_jacobian: Tensor | None = None
    ) -> None:
        """Add residual blocks.

        start: (M,) first active knot. knot_jacobian: (M, k, m, D). residual: (M, m).
        weight: (M or 1, m, m) the effective information (robust weights applied).
        extra_jacobian: (M, m, E) or None. Only the columns some row uses (non-zero) are
            accumulated when they are at most half of E (the rest would add zeros).
        """
        self.changed()
        if knot_jacobian.ndim != 4:
            raise ValueError(f"knot_jacobian must be (M, k = {self.k}, m, D = {self.D}), got {tuple(knot_jacobian.shape)}")
        M, k, m, D = knot_jacobian.shape
        if M == 0:  # e.g. a block whose rows were all dropped as non-finite
            return
        if (k, D) != (self.k, self.D):
            raise ValueError(f"knot_jacobian must be (M, k = {self.k}, m, D = {self.D}), got {tuple(knot_jacobian.shape)}")
        border = (self.B, self.C, self.g_extra)
        used = None
        if extra_jacobian is not None and self.E:
            # The extra columns some row uses: a bias spline's rows touch k of its N knots, so a
            # chunk of rows uses a few of the E columns. The products Jeᵀ W Je cost E² per row;
            # accumulating into the used columns alone and scattering them is the same sum.
            used = torch.nonzero(extra_jacobian.detach().ne(0).flatten(0, 1).any(0)).flatten().to(self.B.device)
            if not len(used):  # e.g. a pose block among IMU blocks: nothing to add to the border
                extra_jacobian, used = None, None
            elif len(used) * 2 > self.E:  # dense enough: the scatter would not pay
                used = None
            else:
                extra_jacobian = extra_jacobian.index_select(2, used)
                e = len(used)
                border = (self.B.new_zeros(self.B.shape[0], e), self.C.new_zeros(e, e), self.g_extra.new_zeros(e))
        self._accumulate(start, knot_jacobian, residual, weight, extra_jacobian, *border)
        if used is not None:
            B, C, g = border
            self.B.index_add_(1, used, B)
            self.C.view(-1).index_add_(0, (used[:, None] * self.E + used).reshape(-1), C.reshape(-1))
            self.g_extra.index_add_(0, used, g)

    def _accumulate(self, start, knot_jacobian, residual, weight, extra_jacobian, B, C, g_extra) -> None:
        """Add the knot block to the band and g_knots, and the border to B (N·D, e), C (e, e) and
        g_extra (e,) for the e columns of ``extra_jacobian`` (M, m, e) (all E, or the used ones)."""
        M, k, m, D = knot_jacobian.shape
        dtype = self.band.dtype
        if self._native(knot_jacobian):
            self._add_native(start, knot_jacobian, residual, weight, extra_jacobian, B, C, g_extra)
            return
        self._check_start(start)
        J = knot_jacobian.to(dtype).permute(0, 2, 1, 3).reshape(M, m, k * D)  # columns: knot-major
        Jt = J.transpose(1, 2).contiguous()  # batched matmul is ~50x slower on the transposed view
        W = weight.to(dtype)
        r = residual.to(dtype)
        WJ = W @ J  # (M, m, kD)
        local = (Jt @ WJ).reshape(M, -1)[:, self._local]  # (M, L)
        first_col = start.to(torch.long).unsqueeze(1) * D  # (M, 1)
        self.band.view(-1).index_add_(0, (self._band_offset + first_col).reshape(-1), local.reshape(-1))
        Wr = (W @ r.unsqueeze(-1)).squeeze(-1)  # (M, m)
        cols = (first_col + torch.arange(k * D)).reshape(-1)  # (M·kD,)
        self.g_knots.index_add_(0, cols, (Jt @ Wr.unsqueeze(-1)).reshape(-1))
        if extra_jacobian is not None and self.E:
            Je = extra_jacobian.to(dtype)
            B.index_add_(0, cols, (WJ.transpose(1, 2) @ Je).reshape(-1, B.shape[1]))
            C += torch.einsum("mae,maf->ef", Je, W @ Je)
            g_extra += torch.einsum("mae,ma->e", Je, Wr)

    def _check_start(self, start: Tensor) -> None:
        """The torch path's bounds test (the native operator makes the same one, with the same
        message): every residual's window of k knots inside 0 … N − 1."""
        s = start.to(torch.long).reshape(-1)
        last = self.N - self.k  # never s + k, which would wrap for a start near INT64_MAX
        bad = (s < 0) | (s > last)
        if bool(bad.any()):
            i = int(bad.nonzero()[0, 0])
            raise RuntimeError(
                f"BandedNormalEquations.add: residual {i} starts at knot {int(s[i])}, outside 0 … {last} "
                f"(N = {self.N} knots, order k = {self.k})"
            )

    def _native(self, knot_jacobian: Tensor) -> bool:
        return (
            _native.AVAILABLE
            and kernels.get_kernels() == "native"
            and self.band.dtype == torch.float64
            and knot_jacobian.device.type == "cpu"
        )

    def _add_native(self, start, knot_jacobian, residual, weight, extra_jacobian, B, C, g_extra) -> None:
        f64 = torch.float64
        J = knot_jacobian.to(f64).contiguous()
        columns = J.new_zeros(0, dtype=torch.long)  # empty: the operator finds the columns some residual uses
        Je = extra_jacobian.to(f64).contiguous() if extra_jacobian is not None and self.E else J.new_zeros(0)
        torch.ops.torchspline.normal_add(
            self.band,
            B,
            C,
            self.g_knots,
            g_extra,
            start.to(torch.long).contiguous(),
            J,
            Je,
            residual.to(f64).contiguous(),
            weight.to(f64).contiguous(),
            columns,
        )

    @property
    def gradient(self) -> Tensor:
        """g = Jᵀ W r over all variables (N·D knot entries, then the E extras)."""
        return torch.cat((self.g_knots, self.g_extra))

    def diagonal(self) -> Tensor:
        """diag(H): the knot entries, then the extras."""
        return torch.cat((self.band[0], self.C.diagonal()))

    def solve(self, damping: float = 0.0, min_diagonal: float = 1e-6, max_diagonal: float = 1e32) -> tuple[Tensor, Tensor]:
        """h = −(H + λ·Δ)⁻¹ g with Δ = diag(H) clamped to [min_diagonal, max_diagonal] (Marquardt's scaling).

        Returns (h, Δ). Raises :class:`NotPositiveDefinite` if a Cholesky factorization fails.
        """
        scale = self.diagonal().clamp(min_diagonal, max_diagonal)
        n = self.N * self.D
        band = self.band.numpy().copy()
        band[0] += damping * scale[:n].numpy()
        C = self.C.numpy() + np.diag(damping * scale[n:].numpy())
        h = -self._solve_system(band, C, self.gradient.numpy()[:, None])[:, 0]
        return torch.from_numpy(h), scale

    def inverse_times(self, rhs: Tensor) -> Tensor:
        """H⁻¹ X for X (N·D + E, s), undamped: banded Cholesky of A and the Schur complement.

        Knot tangent directions the data do not determine (:meth:`undetermined`) are held fixed:
        the result is that of the system without them, and 0 in their rows. Raises
        :class:`NotPositiveDefinite` if the extra parameters' block (the Schur complement) is singular.
        """
        return torch.from_numpy(self._solve_system(None, self.C.numpy(), rhs.to(self.band.dtype).numpy()))

    @staticmethod
    def _factorize(band: np.ndarray) -> tuple[object, bool, int, np.ndarray]:
        """The banded Cholesky of a knot block in band form: by the native operator
        (torchspline::band_cholesky, vectorized along the band) where the kernels are built and
        selected, else by LAPACK's ``dpbtrf``. Returns (factor, native, failed, roots): ``failed``
        the first column whose pivot was not positive (−1: none; the factor is then incomplete),
        ``roots`` L[j, j] of the columns before it (both layouts have them complete there)."""
        if _native.AVAILABLE and kernels.get_kernels() == "native":
            factor, failed = torch.ops.torchspline.band_cholesky(torch.from_numpy(np.ascontiguousarray(band)))
            done = factor.shape[0] if failed < 0 else failed
            return factor, True, failed, factor[:done, 0].numpy()
        factor, info = scipy.linalg.lapack.dpbtrf(band, lower=1)
        if info < 0:  # an argument LAPACK rejects: a bug here, not a property of the data
            raise ValueError(f"dpbtrf rejected argument {-info} (band of shape {band.shape})")
        failed = info - 1 if info > 0 else -1
        done = factor.shape[1] if failed < 0 else failed
        return factor, False, failed, factor[0, :done]

    def _knot_solver(self, band: np.ndarray) -> _KnotSolver:
        """The knot block in band form, factorized once (:class:`_KnotSolver`, :meth:`_factorize`).
        Raises :class:`NotPositiveDefinite` if it is not positive definite (the damped solves)."""
        factor, native, failed, _ = self._factorize(band)
        if failed >= 0:
            raise NotPositiveDefinite(
                f"knot block of the normal equations is not positive definite (the leading minor of order {failed + 1} "
                "is not positive)"
            )
        return _KnotSolver(factor, native)

    def _determined_knot_solver(self, band: np.ndarray) -> _KnotSolver:
        """:meth:`_knot_solver` with the undetermined knot tangent directions held fixed (see the
        module docstring): first the columns no measurement touches, then, column by column, the
        first whose pivot is not positive or below ``PIVOT_RTOL`` of its diagonal, refactorizing
        after each (holding a variable fixed only raises the later pivots, so the earlier columns'
        verdicts stand). Each exclusion past the untouched columns costs one factorization."""
        n = band.shape[1]
        diag = band[0]
        largest = diag.reshape(self.N, self.D).max(axis=0)  # per tangent coordinate (D,)
        excluded = ~(diag > UNTOUCHED_RTOL * np.tile(largest, self.N))  # also NaN
        while True:
            if excluded.all():  # nothing is determined: there is no std to give
                raise NotPositiveDefinite(f"knot block of the normal equations has no determined direction (all {n} held fixed)")
            work = self._held_fixed(band, excluded)
            factor, native, failed, roots = self._factorize(work)
            small = np.flatnonzero(roots**2 < PIVOT_RTOL * work[0, : len(roots)])
            if len(small):
                excluded[small[0]] = True
            elif failed >= 0:
                excluded[failed] = True
            else:
                return _KnotSolver(factor, native, excluded)

    @staticmethod
    def _held_fixed(band: np.ndarray, excluded: np.ndarray) -> np.ndarray:
        """The band of A with the rows and columns of the ``excluded`` variables replaced by the
        identity's (a copy; ``band`` itself where none is excluded)."""
        if not excluded.any():
            return band
        work = band.copy()
        columns = np.flatnonzero(excluded)
        work[1:, columns] = 0.0  # A[j + o, j], below the diagonal in column j
        for o in range(1, band.shape[0]):  # A[j, j − o], row j left of the diagonal: band[o, j − o]
            left = columns[columns >= o] - o
            work[o, left] = 0.0
        work[0, columns] = 1.0
        return work

    def zero_(self) -> None:
        """Set every sum to zero in place (the buffers are reused for another linearization)."""
        for x in (self.band, self.B, self.C, self.g_knots, self.g_extra):
            x.zero_()
        self.changed()

    def changed(self) -> None:
        """Forget the factorization of the sums: called by whatever adds to them."""
        self._undamped = None
        self._border = None

    def border_forward(self) -> np.ndarray:
        """W = L⁻¹ B (N·D, E) for the undamped factorization A = L Lᵀ, computed once and kept: the
        Schur complement is C − Wᵀ W, and A⁻¹ B = L⁻ᵀ W (the misfit-aware covariance) takes only
        the backward substitution from it."""
        if self._border is None:
            self._border = self.undamped_knot_solver().forward(self.B.numpy())
        return self._border

    def undamped_knot_solver(self) -> _KnotSolver:
        """The solver of the accumulated knot block itself (no damping), with its undetermined
        tangent directions held fixed (:meth:`_determined_knot_solver`, :meth:`undetermined`),
        factorized on first use and kept (the covariance and the misfit-aware covariance share it)."""
        solver = self._undamped
        if solver is None:
            solver = self._undamped = self._determined_knot_solver(self.band.numpy())
        return solver

    def undetermined(self) -> Tensor:
        """(N, D) bool: the knot tangent directions the undamped factorization holds fixed (no
        measurement touches them, or their pivot is below ``PIVOT_RTOL`` of their diagonal); all
        False when every knot is determined. Factorizes the knot block if that was not done yet."""
        excluded = self.undamped_knot_solver().excluded
        if excluded is None:
            return torch.zeros(self.N, self.D, dtype=torch.bool)
        return torch.from_numpy(excluded.reshape(self.N, self.D).copy())

    def _solve_system(self, band: np.ndarray | None, C: np.ndarray, X: np.ndarray) -> np.ndarray:
        """[[A, B], [Bᵀ, C]]⁻¹ X (X: (N·D + E, s)) with A given by ``band`` (None: the accumulated,
        undamped one): the Schur complement S = C − Bᵀ A⁻¹ B eliminates the extra parameters.

        With A = L Lᵀ and W = L⁻¹ B: S = C − Wᵀ W, y = S⁻¹ (X_e − Wᵀ L⁻¹ X_k) and
        x = L⁻ᵀ (L⁻¹ X_k − W y) — the E columns of B take the forward substitution only."""
        n = self.N * self.D
        solver = self.undamped_knot_solver() if band is None else self._knot_solver(band)
        if self.E == 0:
            return solver(X)
        B = self.B.numpy()
        forward = solver.forward(np.concatenate((X[:n], B), axis=1))  # one pass for both
        Z, W = forward[:, : X.shape[1]], forward[:, X.shape[1] :]
        S = C - W.T @ W
        try:
            y = scipy.linalg.cho_solve(scipy.linalg.cho_factor(S, lower=True), X[n:] - W.T @ Z)
        except np.linalg.LinAlgError as error:
            raise NotPositiveDefinite(f"parameter block (Schur complement) is not positive definite ({error})") from None
        return np.concatenate((solver.backward(Z - W @ y), y))

    def extra_covariance(self, rcond: float = 1e-10) -> tuple[Tensor, Tensor]:
        """The extra-parameter block of H⁻¹ (E × E), S⁻¹ with S = C − Bᵀ A⁻¹ B, undamped.

        Returns (covariance, observable): ``observable`` (E,) is False for the variables that take
        part in a direction S cannot determine (an eigenvalue of the Jacobi-scaled S below
        ``rcond`` times the largest); their rows and columns of the covariance are inf, the rest is
        the pseudo-inverse restricted to the determined directions. Knot tangent directions the
        data do not determine are held fixed (:meth:`undetermined`): S is then the Schur
        complement of the system without them.
        """
        E = self.E
        if E == 0:
            return torch.zeros(0, 0, dtype=self.band.dtype), torch.zeros(0, dtype=torch.bool)
        W = self.border_forward()  # L⁻¹ B: S = C − Bᵀ A⁻¹ B = C − Wᵀ W
        S = self.C.numpy() - W.T @ W
        S = 0.5 * (S + S.T)
        d = np.sqrt(np.clip(np.diag(S), 0.0, None))
        scaled = np.divide(S, np.outer(d, d), out=np.zeros_like(S), where=np.outer(d, d) > 0)
        eigenvalues, U = np.linalg.eigh(scaled)
        keep = eigenvalues > rcond * max(float(eigenvalues.max()), 0.0)
        observable = (d > 0) & (np.abs(U[:, ~keep]).max(axis=1, initial=0.0) < 1e-6)
        inverse = (U[:, keep] / eigenvalues[keep]) @ U[:, keep].T
        with np.errstate(divide="ignore", invalid="ignore"):
            covariance = inverse / np.outer(d, d)
        covariance[~observable, :] = np.inf
        covariance[:, ~observable] = np.inf
        return torch.from_numpy(covariance), torch.from_numpy(observable)

    def dense(self) -> Tensor:
        """H as a dense matrix ((N·D + E)²) — for tests and small problems only."""
        n = self.N * self.D
        H = torch.zeros(n + self.E, n + self.E, dtype=self.band.dtype)
        for offset in range(self.band.shape[0]):
            idx = torch.arange(n - offset)
            H[idx + offset, idx] = self.band[offset, : n - offset]
        H[:n, :n] = H[:n, :n] + torch.tril(H[:n, :n], -1).T
        H[:n, n:], H[n:, :n], H[n:, n:] = self.B, self.B.T, self.C
        return H
