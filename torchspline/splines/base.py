"""Shared machinery of all uniform splines: the time grid, query location, knot storage with
tangent-space parameters, and the evaluation entry points.

Time convention (DESIGN.md): knots X_0 … X_{N-1} at spacing dt from t0. A query t has
s = (t - t0)/dt, segment i = floor(s) and u = s - i ∈ [0, 1); knots X_i … X_{i+k-1} contribute.
Valid times are [t0, t_max] with t_max = t0 + (N - k + 1)·dt, and t_max itself is evaluated in the
last segment with u = 1.

Each spline kind implements a small functional "kernel" on explicit knot tensors:

- ``_kernel_forward(knots, start, u, R, keep_state)`` → ([value, d/du, …, d^R/du^R], state);
- ``_kernel_backward(knots, start, u, state, grads, need_u, need_knots)`` → (knot gradients,
  gradient w.r.t. u), skipping what is not needed,
  the analytic vector–Jacobian product used by :class:`._function.SplineEvaluate`;
- ``_kernel_jacobians(knots, start, u, R)`` → Jacobian blocks w.r.t. the k active knots;
- ``_evaluate_segments(knots, start, u, R, method)`` → the outputs from plain torch ops (autograd
  records them), for ``method="product"`` and ``backward="autograd"``.
"""

from __future__ import annotations

import math
import operator
from dataclasses import dataclass

import torch
from torch import Tensor, nn

from .. import _validation as V
from ._function import SplineEvaluate

METHODS = ("recursive", "product")
FILLS = ("last", "extrapolate")
BACKWARDS = ("analytic", "autograd")


@dataclass(frozen=True)
class SplineEvaluation:
    """Result of :meth:`UniformSpline.evaluate`; all derivatives are per second.

    Shapes, with *B the (broadcast) batch shape and M the number of query times:
    value — Rd (*B, M, d), SO3 (*B, M, 3, 3), SE3/SO3xR3 (*B, M, 4, 4);
    velocity, acceleration, jerk — Rd (*B, M, d), SO3 (*B, M, 3), SE3/SO3xR3 (*B, M, 6).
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
    size (Rd d, SO3 3, SE3 6, SO3xR3 6 as [translation, rotation]). For Lie groups the value block is
    d Log(X'(t) X(t)⁻¹) / dδ for the left perturbation X_n ← Exp(δ) X_n; velocity and acceleration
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
    index = index.view(*batch, num, *([1] * feature_dims)).expand(*batch, num, *x.shape[len(batch) + 1:])
    return torch.gather(x, len(batch), index).unflatten(len(batch), (start.shape[-1], width))


def scatter_windows(values: Tensor, start: Tensor, length: int, feature_dims: int) -> Tensor:
    """The adjoint of :func:`gather_windows`: sums values (*B', M, width, *F) into rows (*B', length, *F).

    Out-of-place and differentiable (used inside backward passes that support double backward).
    """
    width = values.shape[-1 - feature_dims]
    batch = values.shape[: values.ndim - 2 - feature_dims]
    features = values.shape[values.ndim - feature_dims:]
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


class UniformSpline(nn.Module):
    """Base class: a batch of uniform B-splines of order k sharing dt and t0.

    Knot storage (for single-tensor kinds): ``base_knots`` (a buffer holding a copy of the given
    knots) and, when ``trainable``, a tangent-space parameter ``delta`` (*B, N, D) initialised to
    zero, with
    ``knots = retract(base_knots, delta)`` (Exp(δ)·X̄ on Lie groups, X̄ + δ on R^d). Stock torch
    optimizers update ``delta``; the knots stay on the manifold by construction, and
    :meth:`retract_` folds the step into ``base_knots`` (X̄ ← Exp(δ)X̄, δ ← 0). ``trainable=None``
    (default) means trainable unless the given knots require grad (a network's output), in which
    case gradients flow to them instead.

    Online use (sliding windows): :meth:`append_knots`, :meth:`extend_to` and :meth:`pop_front` grow
    the spline at the end and drop knots at the front, keeping every remaining knot's time.
    """

    tangent_dim: int  # D, set per kind
    knot_trailing_ndim: int  # 1 for R^d (d), 2 for matrix groups (n, n)

    def __init__(self, order: int, dt: float, t0: float) -> None:
        super().__init__()
        self._order = V.check_order(order)
        self._knots_cache = VersionedCache()
        self._dt, self._t0 = V.check_time_parameters(dt, t0)
        # t0 = t0 at construction + (knots dropped by pop_front)·dt, recomputed from these two rather
        # than accumulated, so any sequence of pops totalling c knots gives the same t0 (one rounding).
        self._t0_at_construction = self._t0
        self._knots_dropped = 0

    # ---- knot storage -----------------------------------------------------------------------
    def _init_knot_storage(self, knots: Tensor, trainable: bool | None) -> None:
        trainable = resolve_trainable(trainable, knots.requires_grad)
        # A private contiguous copy: retract_() and load_state_dict write into it, which must never
        # reach the caller's tensor (or fail on an expanded one). Knots that carry an autograd graph
        # are kept as given, so that the graph of an output stays the Function and its inputs.
        if not knots.requires_grad:
            knots = knots.clone(memory_format=torch.contiguous_format)
        self.register_buffer("base_knots", knots)
        if trainable:
            shape = knots.shape[: knots.ndim - self.knot_trailing_ndim] + (self.tangent_dim,)
            self.delta = nn.Parameter(torch.zeros(shape, dtype=knots.dtype, device=knots.device))
        else:
            self.register_parameter("delta", None)

    def _retract(self, base: Tensor, delta: Tensor) -> Tensor:
        """knots from base knots and a tangent step (per kind)."""
        raise NotImplementedError

    def _project(self, knots: Tensor) -> Tensor:
        """Remove rounding drift from knots (per kind; identity on R^d)."""
        return knots

    @property
    def knots(self) -> Tensor:
        """The current knots, on the manifold: base_knots with the pending tangent step applied.

        Without autograd recording, the same (cached) tensor is returned while base_knots and
        delta are unchanged: treat it as read-only (change the knots through base_knots/delta).
        """
        if self.delta is None:
            return self.base_knots
        if torch.is_grad_enabled() and self.delta.requires_grad:  # recorded for autograd: always fresh
            return self._retract(self.base_knots, self.delta)
        # Evaluation without grad: the same tensor while nothing changed, so that per-knot tables
        # computed from it are reused too.
        return self._knots_cache.get((self.base_knots, self.delta), lambda: self._retract(self.base_knots, self.delta))

    def _knot_tensors(self) -> tuple[Tensor, ...]:
        """The knot tensors the kernels take (one tensor, or (rotations, positions) for SO3xR3)."""
        return (self.knots,)

    @torch.no_grad()
    def retract_(self) -> "UniformSpline":
        """Fold the pending tangent step into the knots: X̄ ← Exp(δ)·X̄ (re-orthonormalized), δ ← 0.

        The knots (and so every evaluation) are unchanged up to rounding; call it after optimizer
        steps to keep δ small. A no-op for non-trainable splines.
        """
        if self.delta is None:  # also the case for knots that carry a graph (see resolve_trainable)
            return self
        if not bool(torch.isfinite(self.delta).all()):
            raise ValueError("delta contains non-finite values (the optimizer diverged); the knots were not changed")
        self.base_knots.copy_(self._project(self._retract(self.base_knots, self.delta)))
        self.delta.zero_()
        return self

    # ---- online knot management ---------------------------------------------------------------
    # Growing at the end (basalt knots_push_back, kontiki ExtendTo) and dropping at the front (basalt
    # knots_pop_front) for sliding-window estimation. Each first folds a pending tangent step into the
    # knots (δ = 0), then replaces ``base_knots`` and ``delta`` by new tensors of the new size; knots
    # that stay keep their values and their times, so the curve on the overlapping time range is
    # unchanged up to rounding (~1e-16 relative). Exactly so for R^d after appending with δ = 0; the
    # Lie groups recompute their per-knot tables on tensors of a new size, whose vectorized kernels
    # may round the tail elements differently; a pop changes t0 and so (t - t0)/dt by rounding; and
    # at the old t_max the derivatives of order ≥ k - 1 jump (it is now a knot time, evaluated in the
    # next segment).

    @torch.no_grad()
    def append_knots(self, knots: Tensor) -> int:
        """Append knots at the end (after X_{N-1}); t0 is unchanged and t_max grows by n·dt.

        Args:
            knots: (*B, n, …) with the knots' trailing shape (Rd (d,), SO3 (3, 3), SE3 (4, 4)), the
                spline's batch shape, dtype and device; finite and on the manifold (as for the
                constructor); not requiring grad. They are copied.
        Returns:
            n, the number of knots added. For n > 0 the pending step is folded in first
            (:meth:`retract_`) and ``base_knots`` and ``delta`` become new tensors (see
            :meth:`pop_front` on optimizers); n = 0 leaves the spline untouched.
        Raises:
            ValueError / TypeError for bad knots, and ValueError for a spline whose knots carry an
            autograd graph (extend the network's output and build a new spline instead).
        """
        self._check_resizable()
        return self._append(self._checked_new_knots(knots, "knots"))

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
            knots are added the pending step is folded in first and ``base_knots`` and ``delta``
            become new tensors: re-create optimizers (see :meth:`pop_front`).
        """
        self._check_resizable()
        if fill not in FILLS:
            raise ValueError(f"fill must be one of {FILLS}, got {fill!r}")
        count = self._knots_needed(t)
        if count:
            self._extend(count, fill)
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
            ``base_knots`` and ``delta`` are replaced by new tensors of the new size (as
            :meth:`append_knots` and :meth:`extend_to` do whenever they add knots). An optimizer
            built before still holds the old ``delta``, which no longer belongs to the spline:
            build a new one from ``spline.parameters()`` (its per-element state, e.g. Adam moments,
            would belong to shifted knots anyway). Likewise a ``state_dict`` saved afterwards loads
            only into a spline constructed with the new number of knots (another size raises torch's
            "size mismatch" RuntimeError), and t0 is not part of it: construct with ``t0=spline.t0``.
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
            self._pop(count)
            self._knots_dropped += count
            self._t0 = self._t0_at_construction + self._knots_dropped * self._dt
        return count

    def _check_resizable(self) -> None:
        if self.base_knots.requires_grad:
            raise ValueError(
                f"the knots of this {type(self).__name__} require grad (e.g. a network's output, used as "
                "given): they cannot be resized in place; extend or slice the source tensor and build a "
                "new spline from it"
            )

    def _checked_new_knots(self, knots: object, name: str) -> Tensor:
        """knots to append, validated like the constructor's and against this spline's storage."""
        knots = V.check_tensor(knots, name)
        trailing = tuple(self.base_knots.shape[self.base_knots.ndim - self.knot_trailing_ndim:])
        V.check_knot_shape(knots, name, trailing, 0)
        batch = tuple(knots.shape[: knots.ndim - 1 - self.knot_trailing_ndim])
        if batch != self.batch_shape:
            raise ValueError(
                f"{name} {tuple(knots.shape)} must have the spline's batch shape {self.batch_shape}: "
                f"(*B, n, {', '.join(map(str, trailing))}) with *B = {self.batch_shape}"
            )
        V.check_placement(knots, name, self.dtype, self.device, "the spline's knots")
        if knots.requires_grad:
            raise ValueError(f"{name} to append must not require grad (the spline stores a copy); pass {name}.detach()")
        V.check_finite(knots, name)
        self._check_on_manifold(knots, name)
        return knots

    def _check_on_manifold(self, knots: Tensor, name: str) -> None:
        """Raise unless knots lie on the manifold within ``manifold_tolerance`` (per kind; R^d: always)."""

    def _knots_needed(self, t: object) -> int:
        """The fewest knots to append for t ≤ t_max, up to the rounding :meth:`evaluate` absorbs."""
        t = V.check_real(t, "t")
        excess = t - self.t_max - 8 * torch.finfo(self.dtype).eps * max(abs(self.t0), abs(t), self.dt)
        return max(0, math.ceil(excess / self.dt))

    def _fold_step(self) -> None:
        """retract_() unless δ is already 0 (so knots that are kept stay bit-identical)."""
        if self.delta is not None and bool(self.delta.detach().any()):
            self.retract_()

    def _extend(self, count: int, fill: str) -> None:
        self._fold_step()
        self._append(self._fill_knots(count, fill))

    def _fill_knots(self, count: int, fill: str) -> Tensor:
        """(*B, count, …) knots continuing the spline (see :meth:`extend_to`); needs δ = 0."""
        dim = self.base_knots.ndim - 1 - self.knot_trailing_ndim  # the knot index dimension
        last = self.base_knots.narrow(dim, self.num_knots - 1, 1)
        if fill == "last":
            return last.expand(*last.shape[:dim], count, *last.shape[dim + 1:])
        previous = self.base_knots.narrow(dim, self.num_knots - 2, 1)
        steps = torch.arange(1, count + 1, dtype=self.dtype, device=self.device)
        return self._extrapolate(previous, last, steps)

    def _extrapolate(self, previous: Tensor, last: Tensor, steps: Tensor) -> Tensor:
        """Knots X_{N-1+j} for j in ``steps`` (count,) from X_{N-2}, X_{N-1} (*B, 1, …): (*B, count, …)."""
        raise NotImplementedError

    def _append(self, knots: Tensor) -> int:
        """Append validated knots (*B, n, …); returns n."""
        dim = knots.ndim - 1 - self.knot_trailing_ndim
        n = knots.shape[dim]
        if n:
            self._fold_step()
            self._replace_knots(torch.cat((self.base_knots, knots), dim=dim))
        return n

    def _pop(self, count: int) -> None:
        """Drop the first ``count`` knots (t0 is advanced by :meth:`pop_front`)."""
        self._fold_step()
        dim = self.base_knots.ndim - 1 - self.knot_trailing_ndim
        # A copy, not a view: the old storage is released and later in-place writes (retract_,
        # solver steps, load_state_dict) cannot reach it.
        kept = self.base_knots.narrow(dim, count, self.num_knots - count)
        self._replace_knots(kept.clone(memory_format=torch.contiguous_format))

    def _replace_knots(self, base: Tensor) -> None:
        """New knot storage of a new size: the buffer, a zero δ of matching shape, fresh caches."""
        self.base_knots = base  # stays the registered buffer (nn.Module.__setattr__)
        if self.delta is not None:
            shape = base.shape[: base.ndim - self.knot_trailing_ndim] + (self.tangent_dim,)
            frozen = not self.delta.requires_grad  # keep a parameter the user froze frozen
            self.delta = nn.Parameter(base.new_zeros(shape), requires_grad=not frozen)
        self._reset_caches()

    def _reset_caches(self) -> None:
        # The caches would miss on the new tensors anyway; fresh ones release the old tensors.
        self._knots_cache = VersionedCache()

    def __getstate__(self) -> dict:
        # pickle / deepcopy / torch.save: the derived per-knot caches are rebuilt on first use,
        # not stored (they would double the size of a saved module).
        return {k: VersionedCache() if isinstance(v, VersionedCache) else v for k, v in self.__dict__.items()}

    # ---- properties -----------------------------------------------------------------------
    @property
    def order(self) -> int:
        """k: the number of knots that contribute at any time (degree k - 1)."""
        return self._order

    @property
    def dt(self) -> float:
        """Knot spacing in seconds."""
        return self._dt

    @property
    def t0(self) -> float:
        """Time of knot 0 (the start of the valid range)."""
        return self._t0

    @property
    def num_knots(self) -> int:
        """N, the number of knots per trajectory."""
        return self.base_knots.shape[-1 - self.knot_trailing_ndim]

    @property
    def batch_shape(self) -> tuple[int, ...]:
        """*B, the leading batch shape of the knots."""
        return tuple(self.base_knots.shape[: self.base_knots.ndim - 1 - self.knot_trailing_ndim])

    @property
    def dtype(self) -> torch.dtype:
        return self.base_knots.dtype

    @property
    def device(self) -> torch.device:
        return self.base_knots.device

    @property
    def t_max(self) -> float:
        """End of the valid range, t0 + (N - k + 1)·dt."""
        return self._t0 + (self.num_knots - self._order + 1) * self._dt

    def extra_repr(self) -> str:
        return (
            f"order={self.order}, num_knots={self.num_knots}, dt={self.dt:g}, t0={self.t0:g}, "
            f"batch_shape={self.batch_shape}, dtype={self.dtype}"
        )

    # ---- query location ---------------------------------------------------------------------
    def _as_times(self, t: object) -> Tensor:
        """Validated query-time tensor (M,) or (*Bt, M) with the knots' dtype and device."""
        if not isinstance(t, Tensor):
            t = torch.as_tensor(t, dtype=self.dtype, device=self.device)
        if not t.is_floating_point():
            raise TypeError(f"query times t must be a floating-point tensor, got {t.dtype}")
        V.check_placement(t, "query times t", self.dtype, self.device, "the knots")
        if t.ndim == 0:
            raise ValueError("query times t must have shape (M,) or (*B, M), got a 0-d tensor; use t.reshape(1)")
        if t.ndim > 1:
            V.broadcast_batch(self.batch_shape, tuple(t.shape[:-1]), "query times")
        if t.numel():
            # One host sync: NaN propagates through min/max, so finite extremes mean finite times.
            t_min, t_max = torch.stack(torch.aminmax(t.detach())).tolist()
            if not (math.isfinite(t_min) and math.isfinite(t_max)):
                V.check_finite(t.detach(), "query times t")
            slack = self.time_slack(t.dtype)
            if slack > 0.1 * self.dt:  # 8 ulps of |t| exceed a tenth of a segment: u is meaningless
                raise ValueError(
                    f"{t.dtype} times cannot resolve the segment position: |t| up to "
                    f"{max(abs(self.t0), abs(self.t_max)):g} s with dt = {self.dt:g} s; use float64 "
                    "or times relative to a nearby t0"
                )
            if t_min < self.t0 - slack or t_max > self.t_max + slack:
                raise ValueError(
                    f"query times must lie in [t0, t_max] = [{self.t0!r}, {self.t_max!r}], "
                    f"got values in [{t_min!r}, {t_max!r}]"
                )
        return t

    def time_slack(self, dtype: torch.dtype) -> float:
        """How far (s) beyond [t0, t_max] a query may fall as rounding: 8 ulps of the largest |t|."""
        return 8 * torch.finfo(dtype).eps * max(abs(self.t0), abs(self.t_max), self.dt)

    def _query(self, t: object) -> tuple[Tensor, Tensor]:
        """Validated times and their segment indices."""
        t = self._as_times(t)
        return t, self.segment_start(t)

    def segment_start(self, t: Tensor) -> Tensor:
        """Index of the first active knot (long, same shape as t) for validated times t."""
        s = (t.detach() - self.t0) / self.dt
        return torch.floor(s).clamp(0, self.num_knots - self.order).long()

    def normalized_time(self, t: Tensor, start: Tensor) -> Tensor:
        """u = (t - t0)/dt - start ∈ [0, 1] (differentiable in t).

        The clamp only absorbs rounding at t0 and t_max: callers validate the range first
        (:meth:`_as_times`).
        """
        raw = (t - self.t0) / self.dt - start
        # Clamp the value but keep du/dt = 1/dt: a plain clamp would zero the time gradient of the
        # autograd and product-rule paths at t_max (where rounding can put raw a hair above 1).
        return raw + (raw.detach().clamp(0.0, 1.0) - raw.detach())

    def locate(self, t: Tensor) -> tuple[Tensor, Tensor]:
        """Segment indices and normalized times of query times t.

        t: (M,) shared by all trajectories, or (*Bt, M) with *Bt broadcastable against the batch
        shape. Returns ``start`` (long, same shape as t): the index of the first active knot, and
        ``u`` in [0, 1]. Raises for non-finite t, t outside [t0, t_max] (beyond a few ulps of
        rounding), and for a dtype or device that differs from the knots'.
        """
        t, start = self._query(t)
        return start, self.normalized_time(t, start)

    # ---- evaluation -------------------------------------------------------------------------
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
        t, start = self._query(t)
        knots = self._knot_tensors()
        needs_grad = torch.is_grad_enabled() and (t.requires_grad or any(k.requires_grad for k in knots))
        if method == "recursive" and backward == "analytic" and needs_grad:
            outputs = list(SplineEvaluate.apply(self, derivatives, start, t, *knots))
        else:
            u = self.normalized_time(t, start)
            if method == "recursive" and backward == "analytic":
                raw, _ = self._kernel_forward(knots, start, u, derivatives, False)
            else:
                raw = self._evaluate_segments(knots, start, u, derivatives, method)
            outputs = self._per_second(raw)
        return SplineEvaluation(*(outputs + [None] * (4 - len(outputs))))

    def forward(
        self, t: Tensor, derivatives: int = 2, method: str = "recursive", backward: str = "analytic"
    ) -> SplineEvaluation:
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
        t, start = self._query(t)
        with torch.no_grad():
            knots = tuple(k.detach() for k in self._knot_tensors())
            blocks = self._kernel_jacobians(knots, start, self.normalized_time(t.detach(), start), derivatives)
        blocks = [b / self.dt**r for r, b in enumerate(blocks)]
        batch = blocks[0].shape[:-4]
        start_index = start.expand(*batch, start.shape[-1])
        return SplineJacobians(start_index, *(blocks + [None] * (3 - len(blocks))))

    def _per_second(self, outputs: list[Tensor]) -> list[Tensor]:
        """Chain rule through u = (t - t0)/dt: the r-th u-derivative divided by dt^r."""
        return [outputs[0]] + [x / self.dt**r for r, x in enumerate(outputs[1:], start=1)]

    # ---- kernels (per kind) -------------------------------------------------------------------
    def _kernel_forward(self, knots, start, u, derivatives, keep_state):
        raise NotImplementedError

    def _kernel_backward(self, knots, start, u, state, grads, need_u, need_knots):
        raise NotImplementedError

    def _kernel_jacobians(self, knots, start, u, derivatives):
        raise NotImplementedError

    def _evaluate_segments(self, knots, start, u, derivatives, method):
        raise NotImplementedError
