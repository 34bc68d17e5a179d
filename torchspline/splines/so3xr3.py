"""The split representation SO(3) × R³: a rotation spline and an independent position spline
sharing one time grid (Furgale's notes §3, paper 000 §6.2)."""

from __future__ import annotations

import torch
from torch import Tensor

from .. import _validation as V
from ..lie import se3
from .base import UniformSpline
from .rd import RdSpline
from .so3 import SO3Spline


class SO3xR3Spline(UniformSpline):
    """A batch of split splines: rotation R(t) on SO(3) and position p(t) in R³.

    The value is assembled as the homogeneous matrix [[R, p], [0, 1]] (*B, M, 4, 4). Derivatives
    are 6-vectors [translational (world frame), rotational (body frame)]: velocity [ṗ, ω],
    acceleration [p̈, ω̇], jerk [p⃛, ω̈] — translation first, like the SE(3) twist, but note the
    translational part is in the world frame (unlike the SE(3) body twist).

    Args:
        rotations: (*B, N, 3, 3) rotation knots (body → world).
        positions: (*B, N, 3) position knots (world frame), same *B and N.
        order: k ≥ 2. dt: knot spacing (> 0, seconds). t0: time of knot 0.
    """

    def __init__(
        self, rotations: Tensor, positions: Tensor, order: int = 4, dt: float = 1.0, t0: float = 0.0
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
        self.rotation = SO3Spline(rotations, order, dt, t0)
        self.position = RdSpline(positions, order, dt, t0)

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

    def _evaluate_segments(self, start: Tensor, u: Tensor, derivatives: int, method: str) -> list[Tensor]:
        rot = self.rotation._evaluate_segments(start, u, derivatives, method)
        pos = self.position._evaluate_segments(start, u, derivatives, method)
        # Per-trajectory times may broadcast one of the parts to a larger batch than the other.
        value = se3.from_rotation_translation(rot[0], pos[0])
        return [value] + [torch.cat(torch.broadcast_tensors(p, w), dim=-1) for p, w in zip(pos[1:], rot[1:])]
