"""SO(2) in component-major layout: angles (1, *b), rotations (2, 2, *b) (see the package docstring).

Formulas are those of :mod:`torchspline.lie.so2`; only the storage order differs. SO(2) is abelian,
so the adjoint actions and Jacobians are identities and the brackets vanish: those functions return
their vector argument (a broadcast view, not a copy) or zeros, with the broadcast batch shape of
both arguments, as the per-query recursions expect.
"""

from __future__ import annotations

import torch
from torch import Tensor

from .so3 import dot, recorded  # noqa: F401  (dot is part of the kernel interface)

ELEMENT_SHAPE = (2, 2)  # leading dims of a group element
TANGENT_DIM = 1


def _batch_shape(a: Tensor, a_dims: int, b: Tensor, b_dims: int) -> tuple[int, ...]:
    """The broadcast batch shape of a (a_dims component dims first) and b (b_dims component dims first).

    Equal shapes (the usual case) skip torch.broadcast_shapes, which costs ~10 µs a call.
    """
    sa, sb = a.shape[a_dims:], b.shape[b_dims:]
    if sa == sb:
        return tuple(sa)
    return tuple(torch.broadcast_shapes(sa, sb))


def _broadcast_vector(v: Tensor, batch: tuple[int, ...]) -> Tensor:
    """v (D, *b') as a (D, *batch) view."""
    return v if tuple(v.shape[1:]) == batch else v.expand(v.shape[0], *batch)


def cross(a: Tensor, b: Tensor) -> Tensor:
    """Planar cross product a × b = a₀ b₁ - a₁ b₀: (2, *b), (2, *b) -> (*b)."""
    return torch.addcmul(a[0] * b[1], a[1], b[0], value=-1)


def matvec(R: Tensor, v: Tensor) -> Tensor:
    """R v: (2, 2, *b), (2, *b) -> (2, *b), as a sum of columns times components."""
    return (R[:, 0] * v[0]).addcmul_(R[:, 1], v[1])


def matvec_transpose(R: Tensor, v: Tensor) -> Tensor:
    """Rᵀ v: (2, 2, *b), (2, *b) -> (2, *b), as a sum of rows times components."""
    return (R[0] * v[0]).addcmul_(R[1], v[1])


def compose(A: Tensor, B: Tensor) -> Tensor:
    """A B: (2, 2, *b), (2, n, *b) -> (2, n, *b), as two outer products of columns and rows."""
    return (A[:, 0:1] * B[0:1]).addcmul_(A[:, 1:2], B[1:2])


def exp(theta: Tensor) -> Tensor:
    """Exp(θ) = [[cos θ, -sin θ], [sin θ, cos θ]]: (1, *b) -> (2, 2, *b)."""
    t = theta[0]
    if recorded(theta):
        c, s = torch.cos(t), torch.sin(t)
        return torch.stack((c, -s, s, c)).unflatten(0, (2, 2))
    out = theta.new_empty((2, 2) + t.shape)
    torch.cos(t, out=out[0, 0])
    torch.sin(t, out=out[1, 0])
    torch.neg(out[1, 0], out=out[0, 1])
    out[1, 1].copy_(out[0, 0])
    return out


def inverse_adjoint_apply(R: Tensor, v: Tensor) -> Tensor:
    """Adj_{R⁻¹} v = v (broadcast to the batch of R)."""
    return _broadcast_vector(v, _batch_shape(R, 2, v, 1))


def inverse_adjoint_transpose_apply(R: Tensor, g: Tensor) -> Tensor:
    """Adj_{R⁻¹}ᵀ g = g (broadcast to the batch of R)."""
    return _broadcast_vector(g, _batch_shape(R, 2, g, 1))


def bracket(a: Tensor, b: Tensor) -> Tensor:
    """[a^, b^]^∨ = 0."""
    return a.new_zeros((1,) + _batch_shape(a, 1, b, 1))


def ad_transpose_apply(v: Tensor, g: Tensor) -> Tensor:
    """ad_vᵀ g = 0."""
    return g.new_zeros((1,) + _batch_shape(v, 1, g, 1))


def right_jacobian_transpose_apply(theta: Tensor, y: Tensor) -> Tensor:
    """J_r(θ)ᵀ y = y (broadcast to the batch of θ)."""
    return _broadcast_vector(y, _batch_shape(theta, 1, y, 1))


def right_tangent_gradient(R: Tensor, G: Tensor) -> Tensor:
    """Cotangent of R Exp(ε) from a matrix gradient G (2, 2, *b): M₁₀ - M₀₁ with M = RᵀG, (1, *b)."""
    # M₁₀ - M₀₁ = (R₀₁ G₀₀ + R₁₁ G₁₀) - (R₀₀ G₀₁ + R₁₀ G₁₁)
    out = torch.addcmul(R[0, 1] * G[0, 0], R[1, 1], G[1, 0])
    return out.addcmul_(R[0, 0], G[0, 1], value=-1).addcmul_(R[1, 0], G[1, 1], value=-1).unsqueeze(0)


def from_matrices(R: Tensor) -> Tensor:
    """(..., 2, 2) standard layout -> (2, 2, ...) contiguous."""
    return R.movedim((-2, -1), (0, 1)).contiguous()


def to_matrices(R: Tensor) -> Tensor:
    """(2, 2, *b) -> (*b, 2, 2) in the standard layout (a view)."""
    return R.movedim((0, 1), (-2, -1))
