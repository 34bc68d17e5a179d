"""The split representation SO(3) × R³: a rotation spline and an independent position spline
sharing one time grid (Furgale's notes §3, paper 000 §6.2)."""

from __future__ import annotations

import torch
from torch import Tensor

from .. import _validation as V
from ..lie import se3
from ._lie_group import _add
from .base import UniformSpline
from .rd import RdSpline
from .so3 import SO3Spline


class SO3xR3Spline(UniformSpline):
    """A batch of split splines: rotation R(t) on SO(3) and position p(t) in R³.

    The value is assembled as the homogeneous matrix [[R, p], [0, 1]] (*B, M, 4, 4). Derivatives
    are 6-vectors [translational (world frame), rotational (body frame)]: velocity [ṗ, ω],
    acceleration [p̈, ω̇], jerk [p⃛, ω̈] — translation first, like the SE(3) twist, but note the
    translational part is in the world frame (unlike the SE(3) body twist). Jacobian blocks use the
    tangent [translation, rotation] (D = 6) and are block diagonal; the value block is that of the
    error [p' - p, Log(R' Rᵀ)].

    Args:
        rotations: (*B, N, 3, 3) rotation knots (body → world).
        positions: (*B, N, 3) position knots (world frame), same *B and N.
        order: k ≥ 2. dt: knot spacing (> 0, seconds). t0: time of knot 0.
        trainable: the parts ``rotation`` (an :class:`SO3Spline`) and ``position`` (an
            :class:`RdSpline`) each get their tangent parameter ``delta``.
    """

    tangent_dim = 6

    def __init__(
        self, rotations: Tensor, positions: Tensor, order: int = 4, dt: float = 1.0, t0: float = 0.0,
        trainable: bool | None = None,
    ) -> None:
        super().__init__(order, dt, t0)
        rotations = V.check_tensor(rotations, "rotations")
        positions = V.check_tensor(positions, "positions")
        V.check_knot_shape(positions, "positions", (3,), self.order)
        V.check_knot_shape(rotations, "rotations", (3, 3), self.order)
        if positions.shape[:-1] != rotations.shape[:-2]:
            raise ValueError(
                f"rotations {tuple(rotations.shape)} and positions {tuple(positions.shape)} must have "
                "the same batch shape and number of knots: (*B, N, 3, 3) and (*B, N, 3)"
            )
        V.check_placement(positions, "positions", rotations.dtype, rotations.device, "rotations")
        # Checked here too so that errors name the argument (the parts call everything "knots").
        V.check_finite(rotations.detach(), "rotations")
        V.check_finite(positions.detach(), "positions")
        V.check_rotations(rotations.detach(), "rotations")
        self.rotation = SO3Spline(rotations, order, dt, t0, trainable)
        self.position = RdSpline(positions, order, dt, t0, trainable)

    @property
    def rotations(self) -> Tensor:
        """(*B, N, 3, 3) rotation knots."""
        return self.rotation.knots

    @property
    def positions(self) -> Tensor:
        """(*B, N, 3) position knots."""
        return self.position.knots

    @property
    def knots(self) -> Tensor:
        """(*B, N, 4, 4) knots assembled as homogeneous matrices [[R_n, p_n], [0, 1]]."""
        return se3.from_rotation_translation(self.rotations, self.positions)

    def _knot_tensors(self) -> tuple[Tensor, Tensor]:
        return (self.rotations, self.positions)

    @torch.no_grad()
    def retract_(self) -> "SO3xR3Spline":
        """Fold the pending steps of both parts into their knots (see :meth:`UniformSpline.retract_`)."""
        self.rotation.retract_()
        self.position.retract_()
        return self

    # ---- online knot management: both parts alike (see UniformSpline.append_knots) -------------
    @torch.no_grad()
    def append_knots(self, rotations: Tensor, positions: Tensor) -> int:
        """Append knots at the end of both parts; returns n (see :meth:`UniformSpline.append_knots`).

        Args:
            rotations: (*B, n, 3, 3) rotation knots; positions: (*B, n, 3) position knots, with the
                spline's batch shape, dtype and device.
        """
        self._check_resizable()
        R = self.rotation._checked_new_knots(rotations, "rotations")
        p = self.position._checked_new_knots(positions, "positions")
        if R.shape[-3] != p.shape[-2]:
            raise ValueError(f"rotations {tuple(R.shape)} and positions {tuple(p.shape)} must append the same number of knots")
        # Both are validated before either part changes, so a bad argument leaves the spline as it was.
        self.rotation._append(R)
        return self.position._append(p)

    def _check_resizable(self) -> None:
        self.rotation._check_resizable()
        self.position._check_resizable()

    def _extend(self, count: int, fill: str) -> None:
        self.rotation._extend(count, fill)
        self.position._extend(count, fill)

    def _pop(self, count: int) -> None:
        self.rotation.pop_front(count)  # each part advances its own t0 like this spline's
        self.position.pop_front(count)

    @property
    def num_knots(self) -> int:
        return self.rotation.num_knots

    @property
    def batch_shape(self) -> tuple[int, ...]:
        return self.rotation.batch_shape

    @property
    def dtype(self) -> torch.dtype:
        return self.rotation.dtype

    @property
    def device(self) -> torch.device:
        return self.rotation.device

    # ---- kernels: the two parts side by side --------------------------------------------------
    @staticmethod
    def _combine(rot: list[Tensor], pos: list[Tensor]) -> list[Tensor]:
        # Per-trajectory times may broadcast one of the parts to a larger batch than the other.
        value = se3.from_rotation_translation(rot[0], pos[0])
        return [value] + [torch.cat(torch.broadcast_tensors(p, w), dim=-1) for p, w in zip(pos[1:], rot[1:])]

    def _evaluate_segments(self, knots, start, u, derivatives, method):
        R, p = knots
        rot = self.rotation._evaluate_segments((R,), start, u, derivatives, method)
        pos = self.position._evaluate_segments((p,), start, u, derivatives, method)
        return self._combine(rot, pos)

    def _kernel_forward(self, knots, start, u, derivatives, keep_state):
        R, p = knots
        rot, rot_state = self.rotation._kernel_forward((R,), start, u, derivatives, keep_state)
        pos, pos_state = self.position._kernel_forward((p,), start, u, derivatives, keep_state)
        return self._combine(rot, pos), ((rot_state, pos_state) if keep_state else None)

    def _kernel_backward(self, knots, start, u, state, grads, need_u, need_knots):
        R, p = knots
        rot_state, pos_state = state
        g_value = grads[0]
        rot_grads = [None if g_value is None else g_value[..., :3, :3]] + [None if g is None else g[..., 3:] for g in grads[1:]]
        pos_grads = [None if g_value is None else g_value[..., :3, 3]] + [None if g is None else g[..., :3] for g in grads[1:]]
        (g_R,), u_rot = self.rotation._kernel_backward((R,), start, u, rot_state, rot_grads, need_u, need_knots[:1])
        (g_p,), u_pos = self.position._kernel_backward((p,), start, u, pos_state, pos_grads, need_u, need_knots[1:])
        grad_u = _add(u_rot, u_pos) if u_pos is not None else u_rot
        return [g_R, g_p], grad_u

    def _kernel_jacobians(self, knots, start, u, derivatives):
        R, p = knots
        rot = self.rotation._kernel_jacobians((R,), start, u, derivatives)
        pos = self.position._kernel_jacobians((p,), start, u, derivatives)
        blocks = []
        for jr, jp in zip(rot, pos):
            jr, jp = torch.broadcast_tensors(jr, jp)  # both (*B, M, k, 3, 3)
            zero = torch.zeros_like(jr)
            top = torch.cat((jp, zero), dim=-1)  # rows: translation
            bottom = torch.cat((zero, jr), dim=-1)  # rows: rotation
            blocks.append(torch.cat((top, bottom), dim=-2))
        return blocks
