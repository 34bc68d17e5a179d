"""Spline kinds as objects: what the rest of the library asks about a kind of spline.

A :class:`SplineKind` describes one kind (R^d, SO(3), SE(3), SO(3)×R³, SE(2), SO(2)): its knot and
tangent layout, how to read the rotation and position out of a value, the left error between two
values and its Jacobian, how to build knots from tangent vectors, and the kinematics the measurement
residuals need. Estimation, fitting, priors and the learning layer ask a spline's ``kind`` instead of
testing its class, so a new kind is one new module (its kind, its kernel, its spline class) and is
then accepted everywhere.

Every kind registers itself under its ``name`` (:func:`kind_by_name` looks it up, e.g. for
``ts.fitting.fit(..., kind="so3")``).

Conventions shared by all kinds: tangent vectors put translation before rotation ([v, ω]); knots are
perturbed on the left, X ← Exp(δ)·X; the value error is the left error Log(X X̃⁻¹) (R^d: p − p̃;
SO(3)×R³: [p − p̃, Log(R R̃ᵀ)]).
"""

from __future__ import annotations

from collections.abc import Callable
from types import ModuleType
from typing import TYPE_CHECKING

import torch
from torch import Tensor

from .. import _validation as V

if TYPE_CHECKING:  # annotations only: the spline modules import this one
    from .base import SplineEvaluation, SplineJacobians, UniformSpline
    from .kernels import SplineKernel

_REGISTRY: dict[str, Callable[[int | None], SplineKind]] = {}


def register_kind(name: str, factory: Callable[[int | None], SplineKind]) -> None:
    """Make a kind available to :func:`kind_by_name` (called by each kind's module); ``factory(dim)``
    returns the kind (``dim`` matters only for R^d)."""
    _REGISTRY[name] = factory


def kind_by_name(name: object, dim: int | None = None) -> SplineKind:
    """The kind registered as ``name``; ``dim`` is d for "rd" (ignored by the groups).

    A :class:`SplineKind` is returned as it is. ValueError for an unknown name or a bad d.
    """
    if isinstance(name, SplineKind):
        return name
    if not isinstance(name, str) or name not in _REGISTRY:
        raise ValueError(f"kind must be one of {kind_names()}, got {name!r}")
    return _REGISTRY[name](dim)


def kind_names() -> tuple[str, ...]:
    """The names of the registered kinds."""
    return tuple(_REGISTRY)


def _restore_kind(name: str, options: dict) -> SplineKind:
    return kind_by_name(name, options.get("dim"))


def apply(A: Tensor, x: Tensor) -> Tensor:
    """A x for (..., m, n) and (..., n)."""
    return (A @ x.unsqueeze(-1)).squeeze(-1)


class SplineKind:
    """One kind of spline: layouts, errors and kinematics (see the module docstring).

    Attributes:
        name: the registry name ("rd", "so3", "se3", "so3xr3", "se2", "so2").
        tangent_dim: D, the size of a knot tangent and of velocity/acceleration vectors.
        value_shape: trailing shape of an evaluated value (and of knots in matrix form): Rd (d,),
            SO3 (3, 3), SE3 and SO3xR3 (4, 4), SE2 (3, 3), SO2 (2, 2).
        euclidean: True for R^d (linear in its knots: closed-form integrals, linear fits).
        rotation_group: the functional Lie module of the rotation part (``ts.so3`` or ``ts.so2``) or None.
        rotation_slice, position_slice: where the rotational / translational components sit in
            tangent and derivative vectors (None when the kind has none).
        position_dim: size of the position (3, 2, d) or None.
        supports_accelerometer: whether :meth:`body_acceleration` is defined (3-D rigid motion).
    """

    name: str = ""
    tangent_dim: int = 0
    value_shape: tuple[int, ...] = ()
    euclidean: bool = False
    rotation_group: ModuleType | None = None
    rotation_slice: slice | None = None
    position_slice: slice | None = None
    position_dim: int | None = None
    supports_accelerometer: bool = False

    @property
    def rotation_tangent_dim(self) -> int | None:
        """The number of rotational components (3 in 3-D, 1 in the plane), or None."""
        return None if self.rotation_slice is None else len(range(self.tangent_dim)[self.rotation_slice])

    @property
    def rotation_matrix_size(self) -> int | None:
        """n of the n×n rotation part (3 in 3-D, 2 in the plane), or None."""
        return {None: None, 3: 3, 1: 2}[self.rotation_tangent_dim]

    # ---- building splines and knots ---------------------------------------------------------
    def make_spline(
        self, knots: Tensor, order: int = 4, dt: float = 1.0, t0: float = 0.0, trainable: bool | None = None
    ) -> UniformSpline:
        """A spline of this kind from knots in value layout (*B, N, *value_shape)."""
        raise NotImplementedError

    def from_tangents(self, tangents: Tensor) -> Tensor:
        """Knots (*B, N, *value_shape) from tangent vectors (*B, N, D) (Exp; R^d: the vectors)."""
        raise NotImplementedError

    def retract(self, knots: Tensor, delta: Tensor) -> Tensor:
        """The knots after the left step Exp(δ)·X for tangent steps δ (*B, N, D) (R^d: X + δ)."""
        raise NotImplementedError

    def retract_knots(self, knots: Tensor, delta: Tensor) -> Tensor:
        """:meth:`retract` as a trainable spline evaluates it (the Lie groups: one native call
        forward and one backward where the operators take the tensors)."""
        return self.retract(knots, delta)

    def spline_from_tangents(self, tangents: Tensor, order: int, dt: float, t0: float) -> UniformSpline:
        """``make_spline(from_tangents(tangents), trainable=False)``, as :class:`~torchspline.SplineLayer`
        builds it in every call (the Lie groups map the tangents with one native call forward and
        one backward where the operators take them; SO(3)×R³ builds its two parts directly)."""
        return self.make_spline(self.from_tangents(tangents), order=order, dt=dt, t0=t0, trainable=False)

    def extrapolate(self, previous: Tensor, last: Tensor, steps: Tensor) -> Tensor:
        """Knots X_{N-1+j} for j in ``steps``, continuing the last relative motion from X_{N-2} to X_{N-1}."""
        raise NotImplementedError

    def make_kernel(self, order: int, backend: str) -> SplineKernel:
        """The per-query kernel of this kind at ``order`` for a kernel backend (see :mod:`.kernels`)."""
        raise NotImplementedError

    def check_values(self, values: Tensor, name: str) -> None:
        """Raise unless values (..., *value_shape) lie on the manifold (R^d: always fine)."""

    def check_knots(self, values: Tensor, name: str) -> None:
        """Raise unless values (..., *value_shape) are finite and on the manifold (the value checks
        of knots; skipped under ``ts.unchecked()``, torch.compile and torch.func transforms)."""
        V.check_finite(values, name)
        self.check_values(values, name)

    def project(self, values: Tensor) -> Tensor:
        """The nearest element of the manifold (removes rounding drift; R^d: identity)."""
        return values

    # ---- reading values -----------------------------------------------------------------------
    def rotation(self, value: Tensor) -> Tensor | None:
        """The rotation matrix part (..., n, n) of a value, or None."""
        return None

    def position(self, value: Tensor) -> Tensor | None:
        """The position part (..., P) of a value, or None."""
        return None

    def angular(self, x: Tensor) -> Tensor:
        """The rotational components of a velocity-like vector (..., D)."""
        return x[..., self.rotation_slice]

    def angular_rows(self, J: Tensor) -> Tensor:
        """The rotational rows of Jacobian blocks (..., D, ·)."""
        return J[..., self.rotation_slice, :]

    # ---- errors -------------------------------------------------------------------------------
    def error(self, value: Tensor, reference: Tensor) -> Tensor:
        """The left error of ``value`` against ``reference`` (..., D): Log(X X̃⁻¹) on groups."""
        raise NotImplementedError

    def error_jacobian(self, error: Tensor) -> Tensor:
        """∂ error / ∂ε (..., D, D) for value ← Exp(ε)·value, at the error ``error`` (J_l⁻¹)."""
        raise NotImplementedError

    def left_velocity(self, value: Tensor, velocity: Tensor) -> Tensor:
        """ε̇ (..., D): the rate of the left perturbation that carries the value along in time
        (X(t + h) ≈ Exp(h ε̇) X(t)), from the spline's velocity output."""
        raise NotImplementedError

    # ---- position kinematics (kinds with a position) -------------------------------------------
    def position_rate(self, value: Tensor, velocity: Tensor) -> Tensor:
        """dp/dt in the world frame (..., P) from the spline's velocity output."""
        raise NotImplementedError

    def position_jacobian(self, value: Tensor, value_blocks: Tensor) -> Tensor:
        """∂p/∂δ blocks (..., k, P, D) from the value's Jacobian blocks (..., k, D, D)."""
        raise NotImplementedError

    # ---- IMU kinematics (3-D rigid motion) ---------------------------------------------------
    def body_acceleration(self, out: SplineEvaluation) -> Tensor:
        """R(t)ᵀ p̈(t) (..., 3): the world acceleration in the body frame."""
        raise NotImplementedError

    def body_acceleration_jacobian(self, out: SplineEvaluation, blocks: SplineJacobians) -> Tensor:
        """∂(Rᵀ p̈)/∂δ blocks (..., k, 3, D)."""
        raise NotImplementedError

    def body_acceleration_rate(self, out: SplineEvaluation) -> Tensor:
        """d/dt (Rᵀ p̈) (..., 3); ``out`` must include the jerk."""
        raise NotImplementedError

    # ---- finite differences ------------------------------------------------------------------
    def finite_velocity(self, first: Tensor, second: Tensor, h: Tensor) -> Tensor:
        """The velocity (in the spline's convention) of moving from ``first`` to ``second`` in h
        seconds (..., D); h (...,) broadcasts."""
        raise NotImplementedError

    def options(self) -> dict:
        """The keyword arguments :func:`kind_by_name` needs besides the name (R^d: ``dim``)."""
        return {}

    def __reduce__(self):
        # Kinds hold functional modules (not picklable): saved splines refer to them by name.
        return (_restore_kind, (self.name, self.options()))

    def describe_value(self) -> str:
        """A shape description such as "(M, 4, 4)" for error messages."""
        return "(M, " + ", ".join(map(str, self.value_shape)) + ")"

    def __repr__(self) -> str:
        return f"{type(self).__name__}()"

    def __eq__(self, other: object) -> bool:
        return type(self) is type(other) and self.value_shape == getattr(other, "value_shape", None)

    def __hash__(self) -> int:
        return hash((type(self), self.value_shape))


def eye_like(x: Tensor, n: int) -> Tensor:
    """The n×n identity in x's dtype and device, broadcast over x's leading dims (..., n, n)."""
    return torch.eye(n, dtype=x.dtype, device=x.device).expand(*x.shape[:-1], n, n)
