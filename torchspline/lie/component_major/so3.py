"""SO(3) in component-major layout: vectors (3, *b), rotations (3, 3, *b) (see the package docstring).

Formulas are those of :mod:`torchspline.lie.so3`; only the storage order differs.
"""

from __future__ import annotations

import torch
from torch import Tensor

from .. import _series

ELEMENT_SHAPE = (3, 3)  # leading dims of a group element
TANGENT_DIM = 3


def recorded(*tensors: Tensor) -> bool:
    """Whether to build results out of place: autograd records ops on these tensors, or torch.compile
    traces them (it fuses the stacks away); otherwise results are written in place (out=)."""
    return _series.traced(*tensors) or (torch.is_grad_enabled() and any(t.requires_grad for t in tensors))


def dot(a: Tensor, b: Tensor) -> Tensor:
    """a · b over the component dim: (D, *b), (D, *b) -> (*b)."""
    return (a * b).sum(0)


def cross(a: Tensor, b: Tensor) -> Tensor:
    """a × b: (3, *b), (3, *b) -> (3, *b) (broadcasting the batch dims)."""
    a0, a1, a2 = a.unbind(0)
    b0, b1, b2 = b.unbind(0)
    if recorded(a, b):
        return torch.stack(
            (
                torch.addcmul(a1 * b2, a2, b1, value=-1),
                torch.addcmul(a2 * b0, a0, b2, value=-1),
                torch.addcmul(a0 * b1, a1, b0, value=-1),
            )
        )
    out = a.new_empty(torch.broadcast_shapes(a.shape, b.shape))
    x, y, z = out.unbind(0)
    torch.mul(a1, b2, out=x).addcmul_(a2, b1, value=-1)
    torch.mul(a2, b0, out=y).addcmul_(a0, b2, value=-1)
    torch.mul(a0, b1, out=z).addcmul_(a1, b0, value=-1)
    return out


# The sums below accumulate in place into a fresh product: autograd allows it (no op saves that
# product for its backward) and it saves an allocation per term.


def matvec(R: Tensor, v: Tensor) -> Tensor:
    """R v: (3, 3, *b), (3, *b) -> (3, *b), as a sum of columns times components."""
    v0, v1, v2 = v.unbind(0)
    return (R[:, 0] * v0).addcmul_(R[:, 1], v1).addcmul_(R[:, 2], v2)


def matvec_transpose(R: Tensor, v: Tensor) -> Tensor:
    """Rᵀ v: (3, 3, *b), (3, *b) -> (3, *b), as a sum of rows times components."""
    v0, v1, v2 = v.unbind(0)
    return (R[0] * v0).addcmul_(R[1], v1).addcmul_(R[2], v2)


def compose(A: Tensor, B: Tensor) -> Tensor:
    """A B: (3, 3, *b), (3, n, *b) -> (3, n, *b), as three outer products of columns and rows."""
    return (A[:, 0:1] * B[0:1]).addcmul_(A[:, 1:2], B[1:2]).addcmul_(A[:, 2:3], B[2:3])


def _rodrigues(a: Tensor, b: Tensor, phi: Tensor, theta2: Tensor) -> Tensor:
    """I + a φ^ + b φ^² = (1 - bθ²) I + b φφᵀ + a φ^ entry by entry: (*b), (*b), (3, *b) -> (3, 3, *b)."""
    x, y, z = phi.unbind(0)
    ax, ay, az = (a * phi).unbind(0)
    bx, by, bz = (b * phi).unbind(0)
    c = 1 - b * theta2
    bxy, bxz, byz = bx * y, bx * z, by * z
    if recorded(a, b, phi):
        return torch.stack(
            (
                torch.addcmul(c, bx, x),
                bxy - az,
                bxz + ay,
                bxy + az,
                torch.addcmul(c, by, y),
                byz - ax,
                bxz - ay,
                byz + ax,
                torch.addcmul(c, bz, z),
            )
        ).unflatten(0, (3, 3))
    out = phi.new_empty((3, 3) + c.shape)
    e = out.flatten(0, 1).unbind(0)
    torch.addcmul(c, bx, x, out=e[0]), torch.sub(bxy, az, out=e[1]), torch.add(bxz, ay, out=e[2])
    torch.add(bxy, az, out=e[3]), torch.addcmul(c, by, y, out=e[4]), torch.sub(byz, ax, out=e[5])
    torch.sub(bxz, ay, out=e[6]), torch.add(byz, ax, out=e[7]), torch.addcmul(c, bz, z, out=e[8])
    return out


def exp(phi: Tensor) -> Tensor:
    """Exp(φ): (3, *b) -> (3, 3, *b)."""
    theta2 = dot(phi, phi)
    sinc, one_minus_cos, _ = _series.rotation_coefficients(theta2)
    return _rodrigues(sinc, one_minus_cos, phi, theta2)


def inverse_adjoint_apply(R: Tensor, v: Tensor) -> Tensor:
    """Adj_{R⁻¹} v = Rᵀ v."""
    return matvec_transpose(R, v)


def inverse_adjoint_transpose_apply(R: Tensor, g: Tensor) -> Tensor:
    """Adj_{R⁻¹}ᵀ g = R g."""
    return matvec(R, g)


def bracket(a: Tensor, b: Tensor) -> Tensor:
    """[a^, b^]^∨ = a × b."""
    return cross(a, b)


def ad_transpose_apply(v: Tensor, g: Tensor) -> Tensor:
    """ad_vᵀ g = g × v."""
    return cross(g, v)


def right_jacobian_transpose_apply(phi: Tensor, y: Tensor) -> Tensor:
    """J_r(φ)ᵀ y = J_l(φ) y = y + a φ×y + b φ×(φ×y), a = (1-cos θ)/θ², b = (θ-sin θ)/θ³."""
    _, a, b = _series.rotation_coefficients(dot(phi, phi))
    phi_y = cross(phi, y)
    return torch.addcmul(torch.addcmul(y, a, phi_y), b, cross(phi, phi_y))


def right_tangent_gradient(R: Tensor, G: Tensor) -> Tensor:
    """Cotangent of R Exp(ε) from a matrix gradient G (3, 3, *b): (M - Mᵀ)^∨ with M = RᵀG."""
    M = compose(R.transpose(0, 1), G)
    return torch.stack((M[2, 1] - M[1, 2], M[0, 2] - M[2, 0], M[1, 0] - M[0, 1]))


def from_matrices(R: Tensor) -> Tensor:
    """(..., 3, 3) standard layout -> (3, 3, ...) contiguous."""
    return R.movedim((-2, -1), (0, 1)).contiguous()


def to_matrices(R: Tensor) -> Tensor:
    """(3, 3, *b) -> (*b, 3, 3) in the standard layout (a view)."""
    return R.movedim((0, 1), (-2, -1))
