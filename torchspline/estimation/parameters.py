"""The spaces the solver's extra parameters live in, each with its own retraction and tangent size.

Knots are on the spline's Lie group; the extra parameters of a problem (biases, gravity, a time
offset, a sensor's rotation) are on one of these:

==================  ======================  ============  ==================================================
space               stored as               tangent size  step h of the solver
==================  ======================  ============  ==================================================
:class:`Euclidean`  a vector (n,)           n             x ← x + h
:class:`Sphere`     a vector (3,), |x| = ρ  2             x ← Exp(B(x) h) x, B(x) an orthonormal basis of x⊥
:class:`Rotation`   a rotation (3, 3)       3             R ← Exp(h) R (a left step, like the knots)
==================  ======================  ============  ==================================================

A sphere holds a direction of fixed length: gravity with a known magnitude has 2 degrees of
freedom, and estimating it as a free 3-vector lets its length trade off against the accelerometer
bias (Kalibr, OpenVINS and VINS-Mono all fix the magnitude).

Residuals differentiate w.r.t. each parameter's *differential coordinates*: the vector entries for
:class:`Euclidean` and :class:`Sphere` (∂r/∂x, (M, m, n)) and the left tangent for
:class:`Rotation` (∂r/∂h of r(Exp(h) R), (M, m, 3)). :meth:`ParameterSpace.tangent_jacobian` turns
those into Jacobians w.r.t. the solver's step (for the sphere ∂r/∂x · (−x^ B(x))).
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from ..lie import so3


class ParameterSpace:
    """The space of one extra parameter: its tangent size, retraction, and local coordinates."""

    name: str

    def standardize(self, value: Tensor, what: str) -> Tensor:
        """The stored form of an initial value (checked); raises ValueError if it is not on the space."""
        raise NotImplementedError

    def tangent_dim(self, value: Tensor) -> int:
        """The number of solver variables of ``value``."""
        raise NotImplementedError

    def retract(self, value: Tensor, step: Tensor) -> Tensor:
        """The value moved by the tangent ``step`` (differentiable, for the autograd Jacobians)."""
        raise NotImplementedError

    def local(self, value: Tensor, reference: Tensor) -> Tensor:
        """The tangent h with ``retract(reference, h) == value`` (the inverse of the retraction)."""
        raise NotImplementedError

    def local_jacobian(self, value: Tensor, reference: Tensor) -> Tensor:
        """∂ local(retract(value, h), reference) / ∂h at h = 0 (t × t): how a solver step at
        ``value`` moves the local coordinates around ``reference`` (identity when they coincide)."""
        zero = value.new_zeros(self.tangent_dim(value))
        return torch.func.jacfwd(lambda h: self.local(self.retract(value, h), reference))(zero)

    def tangent_jacobian(self, value: Tensor, jacobian: Tensor) -> Tensor:
        """∂r/∂h (M, m, t) from the Jacobian in differential coordinates (M, m, n) at ``value``."""
        return jacobian

    def project(self, value: Tensor) -> Tensor:
        """``value`` put back exactly on the space (after many steps have accumulated rounding)."""
        return value

    def resolved(self, value: Tensor) -> ParameterSpace:
        """This space with anything left open fixed by the (standardized) initial value."""
        return self

    def ambient_dim(self, value: Tensor) -> int:
        """The number of differential coordinates residual Jacobians have (their last size)."""
        return self.tangent_dim(value)

    def __repr__(self) -> str:
        return f"{type(self).__name__}()"


class Euclidean(ParameterSpace):
    """A real vector (n,), updated additively: biases, a free gravity vector, time offsets."""

    name = "euclidean"

    def standardize(self, value, what):
        return value.reshape(-1)

    def tangent_dim(self, value):
        return value.numel()

    def retract(self, value, step):
        return value + step

    def local(self, value, reference):
        return value - reference

    def local_jacobian(self, value, reference):
        return torch.eye(value.numel(), dtype=value.dtype, device=value.device)


def tangent_basis(x: Tensor) -> Tensor:
    """An orthonormal basis (3, 2) of the plane ⊥ x (3,), continuous in x away from the switch of
    the helper axis (the coordinate axis least aligned with x)."""
    u = x / x.norm()
    helper = torch.zeros_like(u)
    helper[int(u.detach().abs().argmin())] = 1.0
    b1 = torch.linalg.cross(u, helper)
    b1 = b1 / b1.norm()
    b2 = torch.linalg.cross(u, b1)
    return torch.stack((b1, b2), dim=-1)


class Sphere(ParameterSpace):
    """A 3-vector of fixed length ρ (a direction; 2 degrees of freedom): x ← Exp(B(x) h) x.

    Args:
        radius: ρ; None keeps the length of the initial value.
    """

    name = "sphere"

    def __init__(self, radius: float | None = None) -> None:
        if radius is not None and not (float(radius) > 0 and torch.isfinite(torch.tensor(float(radius)))):
            raise ValueError(f"the sphere's radius must be positive and finite, got {radius}")
        self.radius = None if radius is None else float(radius)

    def standardize(self, value, what):
        value = value.reshape(-1)
        if value.shape != (3,):
            raise ValueError(f"{what} lives on a sphere and must be a 3-vector, got {value.numel()} entries")
        norm = float(value.norm())
        if not norm > 0:
            raise ValueError(f"{what} lives on a sphere and cannot be the zero vector (its direction is undefined)")
        return value * (self.radius / norm) if self.radius is not None else value

    def tangent_dim(self, value):
        return 2

    def ambient_dim(self, value):
        return 3

    def retract(self, value, step):
        rotated = so3.exp(tangent_basis(value.detach()).to(step.dtype) @ step) @ value.unsqueeze(-1)
        return rotated.squeeze(-1)

    def project(self, value):
        return value * (self.radius / value.norm()) if self.radius is not None else value

    def resolved(self, value):
        return self if self.radius is not None else Sphere(float(value.norm()))

    def local(self, value, reference):
        """h (2,) with Exp(B(reference) h) reference = value: the rotation about reference × value
        that takes reference to value, |h| = the angle between them ∈ [0, π].

        Opposite vectors (value = −c·reference, c > 0; within 1e-12 relative) have no such axis:
        every half turn about a direction ⊥ reference takes one to the other. The choice is the
        first axis of B(reference), h = [π, 0]; that is where the map is discontinuous (approaching
        the antipode from different sides gives h of length → π in different directions)."""
        # Written without data-dependent branches (torch.where), so that local_jacobian can run
        # forward-mode autograd through it; at value ∥ reference angle/|axis| → 1/(|r||v|).
        axis = torch.linalg.cross(reference, value)
        n = axis.norm()
        scale = reference.norm() * value.norm()
        cos = reference @ value
        angle = torch.atan2(n, cos)
        small = n <= 1e-12 * scale
        factor = torch.where(small, 1 / scale, angle / torch.where(small, torch.ones_like(n), n))
        h = tangent_basis(reference).transpose(0, 1) @ (axis * factor)
        half_turn = torch.stack((torch.full_like(n, math.pi), torch.zeros_like(n)))  # (constant: finite tangents)
        return torch.where(small & (cos < 0), half_turn, h)

    def tangent_jacobian(self, value, jacobian):
        # d/dh Exp(B h) x at h = 0 is (B h) × x = −x^ B h.
        return jacobian @ (-so3.hat(value) @ tangent_basis(value)).to(jacobian.dtype)

    def __repr__(self):
        return f"Sphere(radius={self.radius})"


class Rotation(ParameterSpace):
    """A rotation (3, 3), updated on the left like the knots: R ← Exp(h) R (re-orthonormalized)."""

    name = "rotation"

    def standardize(self, value, what):
        if value.shape == (9,):
            value = value.reshape(3, 3)
        if value.shape != (3, 3):
            raise ValueError(f"{what} is a rotation and must be a (3, 3) matrix, got {tuple(value.shape)}")
        eye = torch.eye(3, dtype=value.dtype, device=value.device)
        error = float((value.transpose(0, 1) @ value - eye).abs().max())
        if error > 1e-6 or float(torch.linalg.det(value)) < 0:
            raise ValueError(f"{what} must be a rotation (RᵀR = I, det R = +1); RᵀR − I is off by {error:.2e}")
        return so3.project(value)

    def tangent_dim(self, value):
        return 3

    def retract(self, value, step):
        return so3.exp(step) @ value

    def local(self, value, reference):
        return so3.log(value @ reference.transpose(0, 1))

    def local_jacobian(self, value, reference):
        return so3.left_jacobian_inv(self.local(value, reference))

    def project(self, value):
        return so3.project(value)


SPACES = {"euclidean": Euclidean, "sphere": Sphere, "rotation": Rotation}
