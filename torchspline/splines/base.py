"""What every uniform spline shares: the time grid, evaluation through its kind's kernel, saved
state, and growing and shrinking in time; :class:`KnotTensorSpline` adds the storage of one knot
tensor with a tangent-space parameter.

A spline is an ``nn.Module`` built from three parts that the rest of the library can see:

- ``spline.grid`` — the :class:`~.grid.TimeGrid` (order k, dt, t0, N; locating query times);
- ``spline.kind`` — the :class:`~.kind.SplineKind` (layouts, errors, kinematics);
- ``spline.kernel`` — the :class:`~.kernels.SplineKernel` of the active backend for that kind and
  order (the per-query work).

Time convention: knots X_0 … X_{N-1} at spacing dt from t0. A query t has s = (t - t0)/dt, segment
i = floor(s) and u = s - i ∈ [0, 1); knots X_i … X_{i+k-1} contribute. Valid times are [t0, t_max]
with t_max = t0 + (N - k + 1)·dt, and t_max itself is evaluated in the last segment with u = 1.
"""

from __future__ import annotations

import operator
from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor, nn

from .. import _validation as V
from .._tracing import apply_function
from ._function import SplineEvaluate, TracedSplineEvaluate
from .grid import OnTimeGrid, TimeGrid
from .kernels import SplineKernel, forward_per_second, kernel_for, torch_kernel
from .kind import SplineKind

METHODS = ("recursive", "product")
FILLS = ("last", "extrapolate")
BACKWARDS = ("analytic", "autograd")


@dataclass(frozen=True)
class SplineEvaluation:
    """Result of :meth:`UniformSpline.evaluate`; all derivatives are per second.

    Shapes, with *B the (broadcast) batch shape and M the number of query times:
    value — (*B, M, *kind.value_shape): Rd (*B, M, d), SO3 (*B, M, 3, 3), SE3/SO3xR3 (*B, M, 4, 4),
    SE2 (*B, M, 3, 3), SO2 (*B, M, 2, 2);
    velocity, acceleration, jerk — (*B, M, D): Rd d, SO3 3, SE3/SO3xR3 6, SE2 3, SO2 1.
    A derivative that was not requested is None.
    """

    value: Tensor
    velocity: Tensor | None = None
    acceleration: Tensor | None = None
    jerk: Tensor | None = None


@dataclass(frozen=True)
class SplineJacobians:
    """Result of :meth:`UniformSpline.jacobians`: blocks w.r.t. the k knots active at each query.

    start_index: (*B, M) long, the index of the first active knot; block j belongs to knot
    start_index + j. value, velocity, acceleration: (*B, M, k, D_out, D) with D the knot tangent
    size (Rd d, SO3 3, SE3 6, SO3xR3 6 as [translation, rotation], SE2 3, SO2 1). For Lie groups the
    value block is d Log(X'(t) X(t)⁻¹) / dδ for the left perturbation X_n ← Exp(δ) X_n; velocity and acceleration
    blocks are derivatives of the vectors themselves (per second). velocity / acceleration are None
    when derivatives < 1 / < 2.
    """

    start_index: Tensor
    value: Tensor
    velocity: Tensor | None = None
    acceleration: Tensor | None = None


def window_index(start: Tensor, width: int) -> Tensor:
    """start + [0, …, width-1]: (...) -> (..., width)."""
    return start.unsqueeze(-1) + torch.arange(width, device=start.device)


def gather_windows(x: Tensor, start: Tensor, width: int, feature_dims: int) -> Tensor:
    """Consecutive rows x[..., start + j, *F] for j < width.

    x: (*B, L, *F) with ``feature_dims`` = len(F); start: (M,) shared or (*Bs, M) per batch element,
    *Bs broadcastable with *B. Returns (*B', M, width, *F) with *B' the broadcast batch shape.
    """
    row_dim = x.ndim - 1 - feature_dims
    index = window_index(start, width)  # (..., M, width)
    if start.ndim == 1:
        return x.index_select(row_dim, index.reshape(-1)).unflatten(row_dim, index.shape)
    batch = torch.broadcast_shapes(x.shape[:row_dim], start.shape[:-1])
    num = index.shape[-2] * width
    x = x.expand(*batch, *x.shape[row_dim:])
    index = index.expand(*batch, *index.shape[-2:]).reshape(*batch, num)
    index = index.view(*batch, num, *([1] * feature_dims)).expand(*batch, num, *x.shape[len(batch) + 1 :])
    return torch.gather(x, len(batch), index).unflatten(len(batch), (start.shape[-1], width))


def scatter_windows(values: Tensor, start: Tensor, length: int, feature_dims: int) -> Tensor:
    """The adjoint of :func:`gather_windows`: sums values (*B', M, width, *F) into rows (*B', length, *F).

    Out-of-place and differentiable (used inside backward passes that support double backward).
    """
    width = values.shape[-1 - feature_dims]
    batch = values.shape[: values.ndim - 2 - feature_dims]
    features = values.shape[values.ndim - feature_dims :]
    count = values.shape[-2 - feature_dims] * width  # explicit: -1 cannot be inferred for an empty batch
    flat = values.reshape(*batch, count, *features)  # (*B', M·width, *F)
    out = torch.zeros(*batch, length, *features, dtype=values.dtype, device=values.device)
    index = window_index(start, width)
    if start.ndim == 1:
        return out.index_add(len(batch), index.reshape(-1), flat)
    index = index.expand(*batch, *index.shape[-2:]).reshape(*batch, count)
    index = index.view(*index.shape, *([1] * feature_dims)).expand(flat.shape)
    return out.scatter_add(len(batch), index, flat)


def sum_to_batch(x: Tensor, batch: tuple[int, ...], trailing: int) -> Tensor:
    """Sum a gradient (*B', *T) over the dimensions that broadcasting added to reach *B' from *B."""
    lead = x.ndim - trailing - len(batch)
    if lead:
        x = x.sum(dim=tuple(range(lead)))
    dims = tuple(i for i, n in enumerate(batch) if n == 1 and x.shape[i] != 1)
    return x.sum(dim=dims, keepdim=True) if dims else x


class VersionedCache:
    """One value derived from some tensors, reused while they are the same objects, unmodified.

    Tensors count as unmodified while their ``_version`` (bumped by every in-place op, including
    optimizer steps, ``copy_`` and ``load_state_dict``) is unchanged; writes through ``.data``
    bypass it (as they bypass autograd's checks). Inference tensors are never cached. The cache
    holds references to its source tensors, so their ids cannot be reused while it is alive.
    """

    def __init__(self) -> None:
        self._sources: tuple[Tensor, ...] = ()
        self._versions: tuple[int, ...] = ()
        self._value = None

    def get(self, sources: tuple[Tensor, ...], compute):
        if any(s.is_inference() for s in sources):  # inference tensors have no version counter
            return compute()
        versions = tuple(s._version for s in sources)
        hit = len(sources) == len(self._sources) and all(a is b for a, b in zip(sources, self._sources))
        if not (hit and versions == self._versions):
            self._value = compute()
            self._sources, self._versions = sources, versions
        return self._value


def resolve_trainable(trainable: bool | None, knots_require_grad: bool) -> bool:
    """``trainable=None`` (the default) means trainable unless the knots carry an autograd graph."""
    if trainable is None:
        return not knots_require_grad
    if trainable and knots_require_grad:
        raise ValueError(
            "knots that require grad (e.g. a network's output) cannot also get a trainable tangent "
            "parameter; pass trainable=False (gradients then flow to the knots' producer)"
        )
    return bool(trainable)


class UniformSpline(OnTimeGrid, nn.Module):
    """Base class: a batch of uniform B-splines of order k sharing one time grid.

    Subclasses store the knots (:class:`KnotTensorSpline` for one tensor; ``SO3xR3Spline`` as two
    parts over this spline's grid) and implement the knot-storage methods at the end of this class.

    Online use (sliding windows): :meth:`append_knots`, :meth:`extend_to` and :meth:`pop_front` grow
    the spline at the end and drop knots at the front, keeping every remaining knot's time.

    Saved state: ``state_dict`` holds the knot buffers, the tangent parameters and the time grid
    (as extra state), so a spline saved after :meth:`pop_front` or :meth:`extend_to` loads back
    exactly, also into a module constructed with another number of knots or another t0 (its
    storage is resized). Checkpoints saved without the grid keep the receiving module's grid.
    """

    kind: SplineKind

    def __init__(self, kind: SplineKind, grid: TimeGrid) -> None:
        super().__init__()
        self.kind = kind
        self.grid = grid
        self._tables_cache = VersionedCache()

    # ---- time grid (order, dt, t0, t_max, num_knots from OnTimeGrid) ----------------------------
    @property
    def tangent_dim(self) -> int:
        """D, the size of a knot tangent and of the derivative vectors."""
        return self.kind.tangent_dim

    @property
    def kernel(self) -> SplineKernel:
        """The active backend's kernel for this kind and order (see :mod:`torchspline.splines.kernels`)."""
        return kernel_for(self.kind, self.grid.order)

    @property
    def batch_shape(self) -> tuple[int, ...]:
        """*B, the leading batch shape of the knots."""
        first = self._stored_knots()
        return tuple(first.shape[: first.ndim - 1 - self._first_trailing_ndim()])

    @property
    def dtype(self) -> torch.dtype:
        return self._stored_knots().dtype

    @property
    def device(self) -> torch.device:
        return self._stored_knots().device

    def time_slack(self, dtype: torch.dtype) -> float:
        """How far (s) beyond [t0, t_max] a query may fall as rounding: 8 ulps of the largest |t|."""
        return self.grid.time_slack(dtype)

    def extra_repr(self) -> str:
        return (
            f"order={self.order}, num_knots={self.num_knots}, dt={self.dt:g}, t0={self.t0:g}, "
            f"batch_shape={self.batch_shape}, dtype={self.dtype}"
        )

    # ---- query location ---------------------------------------------------------------------
    def _query(self, t: object) -> tuple[Tensor, Tensor, Tensor]:
        """Validated times, their segment indices and unit times u (without a graph)."""
        t = self.grid.check_times(t, self.dtype, self.device, self.batch_shape, values=False)
        start, u = self.grid.locate(t)
        return t, start, u

    def segment_start(self, t: Tensor) -> Tensor:
        """Index of the first active knot (long, same shape as t) for validated times t."""
        return self.grid.segment_start(t)

    def normalized_time(self, t: Tensor, start: Tensor) -> Tensor:
        """u = (t - t0)/dt - start ∈ [0, 1] (differentiable in t); see :meth:`TimeGrid.normalized_time`."""
        return self.grid.normalized_time(t, start)

    def locate(self, t: Tensor) -> tuple[Tensor, Tensor]:
        """Segment indices and normalized times of query times t.

        t: (M,) shared by all trajectories, or (*Bt, M) with *Bt broadcastable against the batch
        shape. Returns ``start`` (long, same shape as t): the index of the first active knot, and
        ``u`` in [0, 1]. Raises for non-finite t, t outside [t0, t_max] (beyond a few ulps of
        rounding), and for a dtype or device that differs from the knots'.
        """
        t, start, _ = self._query(t)
        return start, self.grid.normalized_time(t, start)  # differentiable in t

    # ---- evaluation -------------------------------------------------------------------------
    def knot_tables(self, knots: tuple[Tensor, ...] | None = None) -> Any:
        """The kernel's per-knot tables of the current knots, or of ``knots`` as :meth:`knot_tensors`
        returned them (reused while the knots are unchanged)."""
        knots = self.knot_tensors() if knots is None else knots
        kernel = self.kernel
        if any(k.requires_grad for k in knots):  # a new graph every call: no reuse
            with torch.no_grad():
                return kernel.prepare(tuple(k.detach() for k in knots))
        used, tables = self._tables_cache.get(knots, lambda: (kernel, kernel.prepare(knots)))
        if used is not kernel:  # the backend changed: another kernel's tables may differ
            self._tables_cache = VersionedCache()
            used, tables = self._tables_cache.get(knots, lambda: (kernel, kernel.prepare(knots)))
        return tables

    def evaluate(
        self, t: Tensor, derivatives: int = 2, method: str = "recursive", backward: str = "analytic"
    ) -> SplineEvaluation:
        """Value and time derivatives at times t.

        Args:
            t: (M,) query times shared by all trajectories, or (*B, M) per trajectory.
            derivatives: 0..3, how many time derivatives to compute (3 = jerk).
            method: ``"recursive"`` — the O(k) recurrences of Sommer et al. (default);
                ``"product"`` — the classic product rule, kept as baseline and test oracle.
            backward: ``"analytic"`` (default) — outputs come from one custom autograd Function
                whose backward is the O(k) analytic vector–Jacobian product; ``"autograd"`` —
                the recursive forward in plain torch ops, differentiated by autograd (a
                reference and benchmark baseline). ``method="product"`` always uses autograd.
        Returns:
            :class:`SplineEvaluation` with derivatives per second (chain rule through u = (t-t0)/dt).
        """
        V.check_derivatives(derivatives, 3)
        if method not in METHODS:
            raise ValueError(f"method must be one of {METHODS}, got {method!r}")
        if backward not in BACKWARDS:
            raise ValueError(f"backward must be one of {BACKWARDS}, got {backward!r}")
        t, start, u = self._query(t)
        knots = self.knot_tensors()
        if method == "recursive" and backward == "analytic":
            needs_grad = torch.is_grad_enabled() and (t.requires_grad or any(k.requires_grad for k in knots))
            trailing = tuple(k.ndim - len(self.batch_shape) for k in knots)
            kernel, grid = self.kernel, self.grid
            if torch.compiler.is_compiling():  # traced: tables from the traced knots, no cache
                outputs = list(TracedSplineEvaluate.apply(kernel, grid, None, derivatives, trailing, start, u, t, *knots))
            elif torch._C._are_functorch_transforms_active():  # torch.func: the Function's own rules
                outputs = list(SplineEvaluate.apply(kernel, grid, None, derivatives, trailing, start, None, t, *knots))
            elif needs_grad:
                tables = self.knot_tables(knots)
                outputs = list(apply_function(SplineEvaluate, kernel, grid, tables, derivatives, trailing, start, u, t, *knots))
            else:
                outputs = forward_per_second(kernel, self.knot_tables(knots), start, u, derivatives, grid.dt)
            return SplineEvaluation(*(outputs + [None] * (4 - len(outputs))))
        return self.evaluate_segments(knots, start, self.grid.normalized_time(t, start), derivatives, method)

    def evaluate_segments(
        self, knots: tuple[Tensor, ...], start: Tensor, u: Tensor, derivatives: int, method: str = "recursive"
    ) -> SplineEvaluation:
        """The outputs (per second) for given knot tensors, segment indices and u, from plain
        differentiable torch ops: autograd and forward-mode AD (``torch.func``) can differentiate
        them w.r.t. the knots and u. For solvers' reference Jacobians and tests.

        knots: as :meth:`knot_tensors` returns them (e.g. from :meth:`stepped_knot_tensors`);
        start, u: from :meth:`locate` (u may depend differentiably on a time offset).
        """
        raw = torch_kernel(self.kind, self.order).differentiable(knots, start, u, derivatives, method)
        outputs = self.grid.per_second(raw)
        return SplineEvaluation(*outputs)  # the derivatives not computed default to None

    def forward(self, t: Tensor, derivatives: int = 2, method: str = "recursive", backward: str = "analytic") -> SplineEvaluation:
        """Same as :meth:`evaluate`, so a spline can be used as a layer."""
        return self.evaluate(t, derivatives, method, backward)

    def jacobians(self, t: Tensor, derivatives: int = 2) -> SplineJacobians:
        """Jacobian blocks of value, velocity and acceleration w.r.t. the k active knots (O(k) per query).

        See :class:`SplineJacobians` for shapes and conventions; blocks are computed analytically
        from the same reverse recursion as the backward pass, never as a dense N-wide matrix.
        They are w.r.t. a fresh left perturbation of the current knots; for a trainable spline with
        a pending step δ ≠ 0 that is not d/dδ (they differ by J_l(δ)): call :meth:`retract_` first.
        """
        V.check_derivatives(derivatives, 2)
        t, start, u = self._query(t)
        with torch.no_grad():
            tables = self.knot_tables()
            blocks = self.kernel.jacobians(tables, start, u, derivatives)
        # The kernels' outputs are fresh tensors: scale them in place where they own their memory.
        blocks = [b if r == 0 else (b.div_(self.dt**r) if b.is_contiguous() else b / self.dt**r) for r, b in enumerate(blocks)]
        batch = blocks[0].shape[:-4]
        start_index = start.expand(*batch, start.shape[-1])
        return SplineJacobians(start_index, *blocks)  # the blocks not computed default to None

    # ---- saved state ----------------------------------------------------------------------------
    def get_extra_state(self) -> dict:
        return {"grid": self.grid.state()}

    def set_extra_state(self, state: dict) -> None:
        if not isinstance(state, dict) or "grid" not in state:
            raise ValueError(f"{type(self).__name__}: not a saved spline state: {state!r}")
        self.grid.load_state(state["grid"])
        self._tables_cache = VersionedCache()

    def _load_from_state_dict(
        self, state_dict, prefix, local_metadata, strict, missing_keys, unexpected_keys, error_msgs
    ) -> None:
        # load_state_dict runs the constructor's checks on what it would load (shapes always; finite
        # values and knots on the manifold unless ts.unchecked()), before anything changes: a refused
        # state raises ValueError and leaves the spline as it was.
        extra = prefix + "_extra_state"
        if extra not in state_dict:  # saved before the grid was part of the state: keep this grid
            grid = self.grid.state()
            saved = self._saved_num_knots(state_dict, prefix)
            if saved is not None:  # …with the number of knots saved (the storage is resized to it)
                grid["num_knots"] = saved
            state_dict = {**state_dict, extra: {"grid": grid}}
        self._check_state(state_dict, prefix)
        self._resize_for_state(state_dict, prefix)
        super()._load_from_state_dict(state_dict, prefix, local_metadata, strict, missing_keys, unexpected_keys, error_msgs)

    def _saved_grid(self, state_dict: dict, prefix: str, where: str) -> TimeGrid:
        """The time grid a state would load (validated, not applied)."""
        key = prefix + "_extra_state"
        state = state_dict[key]
        if not isinstance(state, dict) or "grid" not in state:
            raise ValueError(f"{where}: state_dict[{key!r}] is not a saved spline state: {state!r}")
        try:
            return TimeGrid.from_state(state["grid"])
        except (TypeError, ValueError) as error:
            raise ValueError(f"{where}: state_dict[{key!r}]: {error}") from None

    def _check_state(self, state_dict: dict, prefix: str) -> None:
        """Raise ValueError unless ``state_dict`` (what :meth:`_load_from_state_dict` gets) holds a
        valid spline: checked as the constructor checks its arguments, nothing changed."""
        raise NotImplementedError

    def _saved_num_knots(self, state_dict: dict, prefix: str) -> int | None:
        """N of the knots in a state (None if it holds none of the expected rank)."""
        raise NotImplementedError

    def _resize_for_state(self, state_dict: dict, prefix: str) -> None:
        """Give the storage the saved number of knots, so that loading copies into the right shapes."""

    def __getstate__(self) -> dict:
        # pickle / deepcopy / torch.save: the derived per-knot caches are rebuilt on first use,
        # not stored (they would double the size of a saved module).
        return {k: VersionedCache() if isinstance(v, VersionedCache) else v for k, v in self.__dict__.items()}

    # ---- online knot management ---------------------------------------------------------------
    # Growing at the end (basalt knots_push_back, kontiki ExtendTo) and dropping at the front (basalt
    # knots_pop_front) for sliding-window estimation. Each first folds a pending tangent step into the
    # knots (δ = 0), then replaces the stored knots and tangent parameters by new tensors of the new
    # size; knots that stay keep their values and their times, so the curve on the overlapping time
    # range is unchanged up to rounding (~1e-16 relative). Exactly so for R^d after appending with
    # δ = 0; the Lie groups recompute their per-knot tables on tensors of a new size, whose vectorized
    # kernels may round the tail elements differently; a pop changes t0 and so (t - t0)/dt by
    # rounding; and at the old t_max the derivatives of order ≥ k - 1 jump (it is now a knot time,
    # evaluated in the next segment).

    @torch.no_grad()
    def append_knots(self, knots: Any) -> int:
        """Append knots at the end (after X_{N-1}); t0 is unchanged and t_max grows by n·dt.

        Args:
            knots: (*B, n, …) in the kind's knot layout (Rd (d,), SO3 (3, 3), SE3 (4, 4), SE2 (3, 3),
                SO2 (2, 2); SO3xR3: (4, 4) matrices [[R, p], [0, 1]] or a (rotations, positions)
                pair), with the spline's batch shape, dtype and device; finite and on the manifold
                (as for the constructor); not requiring grad. They are copied.
        Returns:
            n, the number of knots added. For n > 0 the pending step is folded in first
            (:meth:`retract_`) and the stored knots and ``delta`` become new tensors (see
            :meth:`pop_front` on optimizers); n = 0 leaves the spline untouched.
        Raises:
            ValueError / TypeError for bad knots, and ValueError for a spline whose knots carry an
            autograd graph (extend the network's output and build a new spline instead).
        """
        self._check_resizable()
        new = self._checked_new_knots(knots)
        return self._append_storage(new)

    @torch.no_grad()
    def extend_to(self, t: float, fill: str = "last") -> int:
        """Append as few knots as needed for t ≤ t_max (kontiki's ExtendTo); a no-op if t ≤ t_max.

        Args:
            t: the time that must become valid (seconds; a float or a one-element tensor). The
                rounding that :meth:`evaluate` absorbs at t_max counts as inside.
            fill: the new knots' values, an initial guess for a solver —
                ``"last"``: copies of the last knot X_{N-1} (the curve slows down towards it);
                ``"extrapolate"``: the last relative motion continued, X_{N-1+j} = X_{N-1} Exp(j d)
                with d = Log(X_{N-2}⁻¹ X_{N-1}) (so X_N = X_{N-1} X_{N-2}⁻¹ X_{N-1}); R^d:
                p_{N-1+j} = p_{N-1} + j (p_{N-1} − p_{N-2}). A spline at constant velocity (a straight
                line, a constant-rate rotation or screw motion) stays at it.
        Returns:
            The number of knots added, ceil((t − t_max)/dt) (0: the spline is untouched). When
            knots are added the pending step is folded in first and the stored knots and ``delta``
            become new tensors: re-create optimizers (see :meth:`pop_front`).
        """
        self._check_resizable()
        if fill not in FILLS:
            raise ValueError(f"fill must be one of {FILLS}, got {fill!r}")
        count = self.grid.knots_needed(V.check_real(t, "t"), self.dtype)
        if count:
            self._extend_storage(count, fill)
        return count

    @torch.no_grad()
    def pop_front(self, count: int = 1) -> int:
        """Drop the first ``count`` knots (basalt's knots_pop_front); t0 advances by count·dt.

        Every remaining knot keeps its time, so the curve on [t0 + count·dt, t_max] is unchanged
        (up to the rounding of the new t0); times before the new t0 are no longer valid.

        Args:
            count: the number of knots to drop (an int ≥ 0); at least ``order`` knots must remain.
        Returns:
            ``count``. For count > 0 the pending step is folded in first (:meth:`retract_`) and
            the stored knots and ``delta`` are replaced by new tensors of the new size (as
            :meth:`append_knots` and :meth:`extend_to` do whenever they add knots). An optimizer
            built before still holds the old ``delta``, which no longer belongs to the spline:
            build a new one from ``spline.parameters()`` (its per-element state, e.g. Adam moments,
            would belong to shifted knots anyway). The new t0 and number of knots are part of
            ``state_dict``.
        """
        self._check_resizable()
        if isinstance(count, bool):
            raise ValueError(f"count must be an integer >= 0, got {count!r}")
        try:
            count = operator.index(count)
        except TypeError:
            raise ValueError(f"count must be an integer >= 0, got {count!r}") from None
        if count < 0:
            raise ValueError(f"count must be an integer >= 0, got {count}")
        if self.num_knots - count < self.order:
            raise ValueError(
                f"pop_front({count}) would leave {self.num_knots - count} knots, but a spline of order "
                f"{self.order} needs at least {self.order} (it has {self.num_knots}); extend it first"
            )
        if count:
            self._drop_front_storage(count)
            self.grid.shift_start(count)
        return count

    # ---- knot storage (per storage layout) ------------------------------------------------------
    def knot_tensors(self) -> tuple[Tensor, ...]:
        """The knot tensors the kernel takes (one tensor, or (rotations, positions) for SO3xR3)."""
        raise NotImplementedError

    @property
    def knots(self) -> Tensor:
        """The current knots (*B, N, *value_shape), on the manifold."""
        raise NotImplementedError

    def retract_(self) -> UniformSpline:
        """Fold the pending tangent step into the knots (X̄ ← Exp(δ)·X̄, δ ← 0)."""
        raise NotImplementedError

    def apply_knot_step_(self, delta: Tensor) -> None:
        """The solver's update, in place: every knot X_n ← Exp(δ_n)·X_n (R^d: p_n + δ_n), projected
        back onto the manifold. delta: (*B, N, D) in the kind's tangent order."""
        raise NotImplementedError

    def stepped_knot_tensors(self, delta: Tensor) -> tuple[Tensor, ...]:
        """The knot tensors after the left step δ (*B, N, D), differentiable in δ (the stored knots
        are constants): what :meth:`evaluate_segments` takes, for autodiff Jacobians."""
        raise NotImplementedError

    def _first_trailing_ndim(self) -> int:
        """The number of trailing (per-knot) dims of the first knot tensor."""
        raise NotImplementedError

    def _stored_knots(self) -> Tensor:
        """The first stored knot tensor (its shape, dtype and device, without applying a pending step)."""
        raise NotImplementedError

    def _check_resizable(self) -> None:
        raise NotImplementedError

    def _checked_new_knots(self, knots: Any) -> Any:
        raise NotImplementedError

    def _append_storage(self, knots: Any) -> int:
        raise NotImplementedError

    def _extend_storage(self, count: int, fill: str) -> None:
        raise NotImplementedError

    def _drop_front_storage(self, count: int) -> None:
        raise NotImplementedError


def check_spline(spline: object, what: str = "spline") -> UniformSpline:
    """spline if it is a torchspline spline, else TypeError."""
    if not isinstance(spline, UniformSpline):
        raise TypeError(f"{what} must be a torchspline spline, got {type(spline).__name__}")
    return spline


class KnotTensorSpline(UniformSpline):
    """A spline whose knots are one tensor (*B, N, *value_shape), with a tangent-space parameter.

    Storage: ``base_knots`` (a buffer holding a copy of the given knots) and, when ``trainable``, a
    tangent-space parameter ``delta`` (*B, N, D) initialised to zero, with
    ``knots = kind.retract(base_knots, delta)`` (Exp(δ)·X̄ on Lie groups, X̄ + δ on R^d). Stock torch
    optimizers update ``delta``; the knots stay on the manifold by construction, and
    :meth:`retract_` folds the step into ``base_knots`` (X̄ ← Exp(δ)X̄, δ ← 0). ``trainable=None``
    (default) means trainable unless the given knots require grad (a network's output), in which
    case gradients flow to them instead.
    """

    def __init__(
        self,
        kind: SplineKind,
        knots: object,
        order: int,
        dt: float,
        t0: float,
        trainable: bool | None,
        grid: TimeGrid | None = None,
    ) -> None:
        order = V.check_order(order)
        knots = V.check_tensor(knots, "knots")
        trailing = kind.value_shape
        V.check_knot_shape(knots, "knots", trailing, order)
        kind.check_knots(knots.detach(), "knots")
        n = knots.shape[knots.ndim - 1 - len(trailing)]
        if grid is None:
            grid = TimeGrid(order, dt, t0, n)
        super().__init__(kind, grid)
        self._knots_cache = VersionedCache()
        trainable = resolve_trainable(trainable, knots.requires_grad)
        # A private contiguous copy: retract_() and load_state_dict write into it, which must never
        # reach the caller's tensor (or fail on an expanded one). Knots that carry an autograd graph
        # are kept as given, so that the graph of an output stays the Function and its inputs.
        if not knots.requires_grad:
            knots = knots.clone(memory_format=torch.contiguous_format)
        self.register_buffer("base_knots", knots)
        if trainable:
            self.delta = nn.Parameter(torch.zeros(self._tangent_shape(knots), dtype=knots.dtype, device=knots.device))
        else:
            self.register_parameter("delta", None)

    def _tangent_shape(self, knots: Tensor) -> tuple[int, ...]:
        return tuple(knots.shape[: knots.ndim - len(self.kind.value_shape)]) + (self.kind.tangent_dim,)

    def _first_trailing_ndim(self) -> int:
        return len(self.kind.value_shape)

    def _stored_knots(self) -> Tensor:
        return self.base_knots

    def _knot_dim(self) -> int:
        """The dimension of the knot index in ``base_knots``."""
        return self.base_knots.ndim - 1 - len(self.kind.value_shape)

    def _stored_count(self) -> int:
        """The number of stored knots (equal to ``grid.num_knots`` except while a spline that shares
        its grid with other parts is being resized part by part)."""
        return self.base_knots.shape[self._knot_dim()]

    @property
    def knots(self) -> Tensor:
        """The current knots, on the manifold: base_knots with the pending tangent step applied.

        Without autograd recording, the same (cached) tensor is returned while base_knots and
        delta are unchanged: treat it as read-only (change the knots through base_knots/delta).
        """
        if self.delta is None:
            return self.base_knots
        retract = self.kind.retract_knots
        if torch.is_grad_enabled() and self.delta.requires_grad:  # recorded for autograd: always fresh
            return retract(self.base_knots, self.delta)
        # Evaluation without grad: the same tensor while nothing changed, so that per-knot tables
        # computed from it are reused too.
        return self._knots_cache.get((self.base_knots, self.delta), lambda: retract(self.base_knots, self.delta))

    def knot_tensors(self) -> tuple[Tensor, ...]:
        return (self.knots,)

    @torch.no_grad()
    def retract_(self) -> KnotTensorSpline:
        """Fold the pending tangent step into the knots: X̄ ← Exp(δ)·X̄ (re-orthonormalized), δ ← 0.

        The knots (and so every evaluation) are unchanged up to rounding; call it after optimizer
        steps to keep δ small. A no-op for non-trainable splines.
        """
        if self.delta is None:  # also the case for knots that carry a graph (see resolve_trainable)
            return self
        if not bool(torch.isfinite(self.delta).all()):
            raise ValueError("delta contains non-finite values (the optimizer diverged); the knots were not changed")
        self.base_knots.copy_(self.kind.project(self.kind.retract(self.base_knots, self.delta)))
        self.delta.zero_()
        return self

    @torch.no_grad()
    def apply_knot_step_(self, delta: Tensor) -> None:
        self._fold_step()
        step = delta.to(self.dtype).reshape(self._tangent_shape(self.base_knots))  # (*B, N, D)
        self.base_knots.copy_(self.kind.project(self.kind.retract(self.base_knots, step)))

    def stepped_knot_tensors(self, delta: Tensor) -> tuple[Tensor, ...]:
        return (self.kind.retract(self.knots.detach(), delta),)

    # ---- resizing ---------------------------------------------------------------------------
    def _check_resizable(self) -> None:
        if self.base_knots.requires_grad:
            raise ValueError(
                f"the knots of this {type(self).__name__} require grad (e.g. a network's output, used as "
                "given): they cannot be resized in place; extend or slice the source tensor and build a "
                "new spline from it"
            )

    def _checked_new_knots(self, knots: object, name: str = "knots") -> Tensor:
        """knots to append, validated like the constructor's and against this spline's storage."""
        knots = V.check_tensor(knots, name)
        trailing = self.kind.value_shape
        V.check_knot_shape(knots, name, trailing, 0)
        batch = tuple(knots.shape[: knots.ndim - 1 - len(trailing)])
        if batch != self.batch_shape:
            raise ValueError(
                f"{name} {tuple(knots.shape)} must have the spline's batch shape {self.batch_shape}: "
                f"(*B, n, {', '.join(map(str, trailing))}) with *B = {self.batch_shape}"
            )
        V.check_placement(knots, name, self.dtype, self.device, "the spline's knots")
        if knots.requires_grad:
            raise ValueError(f"{name} to append must not require grad (the spline stores a copy); pass {name}.detach()")
        self.kind.check_knots(knots, name)
        return knots

    def _fold_step(self) -> None:
        """retract_() unless δ is already 0 (so knots that are kept stay bit-identical)."""
        if self.delta is not None and bool(self.delta.detach().any()):
            self.retract_()

    def _extend_storage(self, count: int, fill: str) -> None:
        self._fold_step()
        self._append_storage(self._fill_knots(count, fill))

    def _fill_knots(self, count: int, fill: str) -> Tensor:
        """(*B, count, …) knots continuing the spline (see :meth:`extend_to`); needs δ = 0."""
        dim = self._knot_dim()
        last = self.base_knots.narrow(dim, self._stored_count() - 1, 1)
        if fill == "last":
            return last.expand(*last.shape[:dim], count, *last.shape[dim + 1 :])
        previous = self.base_knots.narrow(dim, self._stored_count() - 2, 1)
        steps = torch.arange(1, count + 1, dtype=self.dtype, device=self.device)
        return self.kind.extrapolate(previous, last, steps)

    def _append_storage(self, knots: Tensor) -> int:
        """Append validated knots (*B, n, …); returns n."""
        dim = self._knot_dim()
        n = knots.shape[dim]
        if n:
            self._fold_step()
            self._replace_knots(torch.cat((self.base_knots, knots), dim=dim))
        return n

    def _drop_front_storage(self, count: int) -> None:
        """Drop the first ``count`` knots (the grid is advanced by :meth:`pop_front`)."""
        self._fold_step()
        dim = self._knot_dim()
        # A copy, not a view: the old storage is released and later in-place writes (retract_,
        # solver steps, load_state_dict) cannot reach it.
        kept = self.base_knots.narrow(dim, count, self._stored_count() - count)
        self._replace_knots(kept.clone(memory_format=torch.contiguous_format))

    def _replace_knots(self, base: Tensor) -> None:
        """New knot storage of a new size: the buffer, a zero δ of matching shape, fresh caches."""
        self.base_knots = base  # stays the registered buffer (nn.Module.__setattr__)
        if self.delta is not None:
            frozen = not self.delta.requires_grad  # keep a parameter the user froze frozen
            self.delta = nn.Parameter(base.new_zeros(self._tangent_shape(base)), requires_grad=not frozen)
        self.grid.num_knots = base.shape[self._knot_dim()]
        self._knots_cache = VersionedCache()
        self._tables_cache = VersionedCache()

    def _saved_num_knots(self, state_dict: dict, prefix: str) -> int | None:
        saved = state_dict.get(prefix + "base_knots")
        if not isinstance(saved, Tensor) or saved.ndim != self.base_knots.ndim:
            return None
        return saved.shape[self._knot_dim()]

    def _check_state(self, state_dict: dict, prefix: str) -> None:
        where = f"{type(self).__name__}.load_state_dict"
        self._check_saved_knots(state_dict, prefix, self._saved_grid(state_dict, prefix, where), where)

    def _saved_tensor(self, state_dict: dict, key: str, current: Tensor, where: str) -> Tensor:
        """state_dict[key] as it would be copied into ``current`` (its dtype and device)."""
        saved = state_dict[key]
        if not isinstance(saved, Tensor):
            raise ValueError(f"{where}: state_dict[{key!r}] must be a tensor, got {type(saved).__name__}")
        if not saved.is_floating_point():
            raise ValueError(f"{where}: state_dict[{key!r}] must be a floating-point tensor, got {saved.dtype}")
        V.reject_meta(saved, f"{where}: state_dict[{key!r}]")
        return saved.detach().to(dtype=current.dtype, device=current.device)

    def _check_saved_knots(self, state_dict: dict, prefix: str, grid: TimeGrid, where: str) -> None:
        """The constructor's checks on the knots and step a state would load, for the saved ``grid``:
        shapes (always), then finite values, base knots on the manifold, and the knots that would be
        evaluated (Exp(δ)·X̄, R^d: X̄ + δ) finite and on the manifold (not under ts.unchecked())."""
        trailing = self.kind.value_shape
        batch, n = self.batch_shape, grid.num_knots
        expected = (*batch, n, *trailing)
        key = prefix + "base_knots"
        if key in state_dict:
            base = self._saved_tensor(state_dict, key, self.base_knots, where)
        else:  # a partial state (strict=False): the stored knots stay
            base = self.base_knots.detach()
        if tuple(base.shape) != expected or (self.base_knots.requires_grad and expected != tuple(self.base_knots.shape)):
            raise ValueError(
                f"{where}: state_dict[{key!r}] has shape {tuple(base.shape)}, expected {expected}: the batch shape "
                f"{batch}, the N = {n} knots of the saved time grid and the knot shape {trailing}"
                + (" (knots that require grad cannot be resized)" if self.base_knots.requires_grad else "")
            )
        delta = None
        key_delta = prefix + "delta"
        if self.delta is not None:
            expected_delta = (*batch, n, self.kind.tangent_dim)
            if key_delta in state_dict:
                delta = self._saved_tensor(state_dict, key_delta, self.delta, where)
            elif tuple(self.delta.shape) == expected_delta:
                delta = self.delta.detach()
            else:  # resized without a saved step: δ = 0
                delta = None
            if delta is not None and tuple(delta.shape) != expected_delta:
                raise ValueError(
                    f"{where}: state_dict[{key_delta!r}] has shape {tuple(delta.shape)}, expected {expected_delta} "
                    f"(one {self.kind.tangent_dim}-vector per knot of state_dict[{key!r}] {tuple(base.shape)})"
                )
        if not V.checks_enabled():
            return
        V.check_finite(base, f"{where}: state_dict[{key!r}]")
        self.kind.check_values(base, f"{where}: state_dict[{key!r}]")
        if delta is not None:
            V.check_finite(delta, f"{where}: state_dict[{key_delta!r}]")
            knots = self.kind.retract(base, delta)
            name = f"{where}: the evaluated knots retract(state_dict[{key!r}], state_dict[{key_delta!r}])"
            V.check_finite(knots, name)
            self.kind.check_values(knots, name)

    def _resize_for_state(self, state_dict: dict, prefix: str) -> None:
        saved = state_dict.get(prefix + "base_knots")
        if not isinstance(saved, Tensor) or saved.shape == self.base_knots.shape or self.base_knots.requires_grad:
            return
        dim = self._knot_dim()
        same_layout = saved.ndim == self.base_knots.ndim and all(
            a == b for i, (a, b) in enumerate(zip(saved.shape, self.base_knots.shape)) if i != dim
        )
        if same_layout and saved.shape[dim] >= self.order:  # another number of knots: resize, then copy
            self._replace_knots(self.base_knots.new_zeros(saved.shape))
