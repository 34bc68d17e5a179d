"""The split representation SO(3) × R³: a rotation spline and an independent position spline over
one shared time grid (Furgale's notes §3; Sommer et al., CVPR 2020, §6.2): the kind, its kernel (the
two parts' kernels side by side) and the spline."""

from __future__ import annotations

from typing import Any

import torch
from torch import Tensor

from .. import _validation as V
from .. import basis
from ..lie import se3, so3
from . import _rigid_knots
from ._lie_group import _add
from .base import UniformSpline
from .grid import TimeGrid
from .kernels import SplineKernel, backward_per_second, forward_per_second
from .kind import SplineKind, apply, eye_like, register_kind
from .rd import RdSpline, rd_kind
from .so3 import SO3, SO3Spline


class SO3xR3Kind(SplineKind):
    """SO(3) × R³: values [[R, p], [0, 1]]; tangent and derivatives [translation (world),
    rotation (body)], e.g. velocity [ṗ, ω]; the value error is [p − p̃, Log(R R̃ᵀ)].

    IMU kinematics: Rᵀ p̈ directly; its knot Jacobian Rᵀ J2_p + Rᵀ p̈^ J0_R (a left rotation step ε
    turns Rᵀ into Rᵀ Exp(−ε)) and its rate −ω × (Rᵀ p̈) + Rᵀ p⃛.
    """

    name = "so3xr3"
    tangent_dim = 6
    value_shape = (4, 4)
    rotation_group = so3
    rotation_slice = slice(3, 6)
    position_slice = slice(0, 3)
    position_dim = 3
    supports_accelerometer = True

    def make_spline(self, knots, order=4, dt=1.0, t0=0.0, trainable=None):
        # Poses (*B, N, 4, 4) or a (rotations, positions) pair, as SO3xR3Spline (and SE3Spline) take them.
        return SO3xR3Spline(knots, order=order, dt=dt, t0=t0, trainable=trainable)

    def from_tangents(self, tangents):
        return se3.from_rotation_translation(so3.exp(tangents[..., 3:]), tangents[..., :3])

    def spline_from_tangents(self, tangents, order, dt, t0):
        # The parts from the tangents directly, not through (and back out of) 4×4 matrices.
        return SO3xR3Spline(SO3.knots_from_tangents(tangents[..., 3:]), tangents[..., :3], order, dt, t0, trainable=False)

    def make_kernel(self, order, backend):
        return SplitKernel(SO3.make_kernel(order, backend), rd_kind(3).make_kernel(order, backend))

    def check_values(self, values, name):
        V.check_transforms(values, name)

    def project(self, values):
        return se3.from_rotation_translation(so3.project(values[..., :3, :3]), values[..., :3, 3])

    def retract(self, knots, delta):
        return se3.from_rotation_translation(so3.exp(delta[..., 3:]) @ knots[..., :3, :3], knots[..., :3, 3] + delta[..., :3])

    def rotation(self, value):
        return value[..., :3, :3]

    def position(self, value):
        return value[..., :3, 3]

    def error(self, value, reference):
        r_p = value[..., :3, 3] - reference[..., :3, 3]
        return torch.cat((r_p, so3.log(value[..., :3, :3] @ reference[..., :3, :3].transpose(-1, -2))), dim=-1)

    def error_jacobian(self, error):
        J = torch.zeros(*error.shape, 6, dtype=error.dtype, device=error.device)
        J[..., :3, :3] = eye_like(error[..., :3], 3)
        J[..., 3:, 3:] = so3.left_jacobian_inv(error[..., 3:])
        return J

    def left_velocity(self, value, velocity):
        return torch.cat((velocity[..., :3], apply(value[..., :3, :3], velocity[..., 3:])), dim=-1)

    def position_rate(self, value, velocity):
        return velocity[..., :3]

    def position_jacobian(self, value, value_blocks):
        return value_blocks[..., :3, :]

    def body_acceleration(self, out):
        return apply(out.value[..., :3, :3].transpose(-1, -2), out.acceleration[..., :3])

    def body_acceleration_jacobian(self, out, blocks):
        Rt = out.value[..., :3, :3].transpose(-1, -2)
        return (
            Rt.unsqueeze(-3) @ blocks.acceleration[..., :3, :]
            + (Rt @ so3.hat(out.acceleration[..., :3])).unsqueeze(-3) @ blocks.value[..., 3:, :]
        )

    def body_acceleration_rate(self, out):
        w = out.velocity[..., 3:]
        Rt = out.value[..., :3, :3].transpose(-1, -2)
        return -so3.cross(w, apply(Rt, out.acceleration[..., :3])) + apply(Rt, out.jerk[..., :3])

    def finite_velocity(self, first, second, h):
        dp = (second[..., :3, 3] - first[..., :3, 3]) / h[..., None]
        w = so3.log(first[..., :3, :3].transpose(-1, -2) @ second[..., :3, :3]) / h[..., None]
        return torch.cat((dp, w), dim=-1)


SO3XR3 = SO3xR3Kind()


def _so3xr3_kind(dim: int | None = None) -> SO3xR3Kind:
    """The registry's factory: one shared SO3XR3 (``dim`` is ignored)."""
    return SO3XR3


register_kind("so3xr3", _so3xr3_kind)


class SplitKernel:
    """The rotation and position kernels side by side; outputs [[R, p], [0, 1]] and [p^(r), ω^(r)]."""

    def __init__(self, rotation: SplineKernel, position: SplineKernel) -> None:
        self.rotation, self.position = rotation, position
        self.order = rotation.order

    @staticmethod
    def _combine(rot: list[Tensor], pos: list[Tensor]) -> list[Tensor]:
        # Per-trajectory times may broadcast one of the parts to a larger batch than the other.
        value = se3.from_rotation_translation(rot[0], pos[0])
        return [value] + [torch.cat(torch.broadcast_tensors(p, w), dim=-1) for p, w in zip(pos[1:], rot[1:])]

    def prepare(self, knots):
        R, p = knots
        return self.rotation.prepare((R,)), self.position.prepare((p,))

    def forward(self, tables, start, u, derivatives, keep_state):
        rot, rot_state = self.rotation.forward(tables[0], start, u, derivatives, keep_state)
        pos, pos_state = self.position.forward(tables[1], start, u, derivatives, keep_state)
        return self._combine(rot, pos), ((rot_state, pos_state) if keep_state else None)

    def backward(self, tables, start, u, state, grads, need_u, need_knots):
        rot_state, pos_state = state if state else (None, None)
        rot_grads, pos_grads = self._split_grads(grads)
        (g_R,), u_rot = self.rotation.backward(tables[0], start, u, rot_state, rot_grads, need_u, need_knots[:1])
        (g_p,), u_pos = self.position.backward(tables[1], start, u, pos_state, pos_grads, need_u, need_knots[1:])
        return [g_R, g_p], (_add(u_rot, u_pos) if u_pos is not None else u_rot)

    @staticmethod
    def _split_grads(grads):
        g_value = grads[0]
        rot_grads = [None if g_value is None else g_value[..., :3, :3]] + [None if g is None else g[..., 3:] for g in grads[1:]]
        pos_grads = [None if g_value is None else g_value[..., :3, 3]] + [None if g is None else g[..., :3] for g in grads[1:]]
        return rot_grads, pos_grads

    # Per second: each part through its own kernel's per-second path (native or torch).
    def forward_per_second(self, tables, start, u, derivatives, dt):
        rot = forward_per_second(self.rotation, tables[0], start, u, derivatives, dt)
        pos = forward_per_second(self.position, tables[1], start, u, derivatives, dt)
        return self._combine(rot, pos)

    def backward_per_second(self, tables, start, u, grads, need_t, need_knots, dt):
        rot_grads, pos_grads = self._split_grads(grads)
        (g_R,), t_rot = backward_per_second(self.rotation, tables[0], start, u, rot_grads, need_t, need_knots[:1], dt)
        (g_p,), t_pos = backward_per_second(self.position, tables[1], start, u, pos_grads, need_t, need_knots[1:], dt)
        return [g_R, g_p], (_add(t_rot, t_pos) if t_pos is not None else t_rot)

    def jacobians(self, tables, start, u, derivatives):
        rot = self.rotation.jacobians(tables[0], start, u, derivatives)
        # The position blocks are b_j^(r)(u) I (the R³ spline is linear in its points): the weights
        # go straight onto the diagonal, without forming (…, k, 3, 3) blocks of them first.
        w = basis.weights(u, self.order, derivatives, cumulative=False)  # (..., M, R+1, k)
        blocks = []
        for r, jr in enumerate(rot):
            shape = torch.broadcast_shapes(jr.shape[:-2], w.shape[:-2] + w.shape[-1:])  # (*B, M, k)
            block = jr.new_zeros(*shape, 6, 6)  # block-diagonal: translation rows, then rotation rows
            for i in range(3):
                block[..., i, i] = w[..., r, :]
            block[..., 3:, 3:] = jr
            blocks.append(block)
        return blocks

    def differentiable(self, knots, start, u, derivatives, method):
        R, p = knots
        rot = self.rotation.differentiable((R,), start, u, derivatives, method)
        pos = self.position.differentiable((p,), start, u, derivatives, method)
        return self._combine(rot, pos)


class SO3xR3Spline(UniformSpline):
    """A batch of split splines: rotation R(t) on SO(3) and position p(t) in R³ over one time grid.

    The value is assembled as the homogeneous matrix [[R, p], [0, 1]] (*B, M, 4, 4). Derivatives
    are 6-vectors [translational (world frame), rotational (body frame)]: velocity [ṗ, ω],
    acceleration [p̈, ω̇], jerk [p⃛, ω̈] — translation first, like the SE(3) twist, but note the
    translational part is in the world frame (unlike the SE(3) body twist). Jacobian blocks use the
    tangent [translation, rotation] (D = 6) and are block diagonal; the value block is that of the
    error [p' - p, Log(R' Rᵀ)].

    The parts ``rotation`` (an :class:`~torchspline.SO3Spline`) and ``position`` (an
    :class:`~torchspline.RdSpline`) share this spline's ``grid`` object, so growing, shrinking or
    loading the spline moves both. Knots to append are (*B, n, 4, 4) matrices or a
    (rotations, positions) pair.

    Args (the same knot forms as :class:`~torchspline.SE3Spline`'s):
        rotations: (*B, N, 3, 3) rotation knots (body → world), with ``positions``; or, without
            them, (*B, N, 4, 4) poses [[R_n, p_n], [0, 1]] (split into the two parts), or a
            (rotations, positions) pair.
        positions: (*B, N, 3) position knots (world frame), same *B and N; None with poses or a
            pair. (A number as the second positional argument is the order:
            ``SO3xR3Spline(poses, 4, 0.1)``.)
        order: k ≥ 2. dt: knot spacing (> 0, seconds). t0: time of knot 0.
        trainable: the parts each get their tangent parameter ``delta``.

    Raises ValueError for knots of none of the three forms (the message lists them), TypeError
    for arguments the constructor does not take.
    """

    kind = SO3XR3

    def __init__(self, *args, **kwargs) -> None:
        rotations, positions, order, dt, t0, trainable = _rigid_knots.parse("SO3xR3Spline", "rotations", args, kwargs)
        order = V.check_order(order)
        rotations, positions = _rigid_knots.split("SO3xR3Spline", rotations, positions)
        V.check_knot_shape(positions, "positions", (3,), order)
        V.check_knot_shape(rotations, "rotations", (3, 3), order)
        V.check_placement(positions, "positions", rotations.dtype, rotations.device, "rotations")
        # Checked here too so that errors name the argument (the parts call everything "knots").
        SO3.check_knots(rotations.detach(), "rotations")
        V.check_finite(positions.detach(), "positions")
        super().__init__(SO3XR3, TimeGrid(order, dt, t0, rotations.shape[-3]))
        self.rotation = SO3Spline(rotations, order, dt, t0, trainable, grid=self.grid)
        self.position = RdSpline(positions, order, dt, t0, trainable, grid=self.grid)

    # Set through the function's __dict__ (where attribute assignment puts it): typeshed declares no
    # __signature__ on functions, and inspect.signature reads it from there.
    __init__.__dict__["__signature__"] = _rigid_knots.init_signature("rotations")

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

    def knot_tensors(self) -> tuple[Tensor, Tensor]:
        return (self.rotations, self.positions)

    def _first_trailing_ndim(self) -> int:
        return 2

    def _stored_knots(self) -> Tensor:
        return self.rotation.base_knots

    def _parts(self) -> tuple[SO3Spline, RdSpline]:
        return self.rotation, self.position

    # ---- saved state: both parts checked before either loads --------------------------------------
    def _saved_num_knots(self, state_dict: dict, prefix: str) -> int | None:
        return self.rotation._saved_num_knots(state_dict, prefix + "rotation.")

    def _check_state(self, state_dict: dict, prefix: str) -> None:
        where = f"{type(self).__name__}.load_state_dict"
        grid = self._saved_grid(state_dict, prefix, where)
        for name, part in (("rotation", self.rotation), ("position", self.position)):
            part_prefix = f"{prefix}{name}."
            key = part_prefix + "_extra_state"
            if key in state_dict:  # the parts share this spline's grid: their saved copies must agree
                part_grid = part._saved_grid(state_dict, part_prefix, where)
                if part_grid.state() != grid.state():
                    raise ValueError(
                        f"{where}: state_dict[{key!r}] holds the time grid {part_grid}, but "
                        f"state_dict[{prefix + '_extra_state'!r}] holds {grid}: the parts share one grid"
                    )
            part._check_saved_knots(state_dict, part_prefix, grid, where)

    @torch.no_grad()
    def retract_(self) -> SO3xR3Spline:
        """Fold the pending steps of both parts into their knots (see :meth:`KnotTensorSpline.retract_`)."""
        self.rotation.retract_()
        self.position.retract_()
        return self

    def _split_step(self, delta: Tensor) -> tuple[Tensor, Tensor]:
        """[δ_p, δ_R] (*B, N, 6) → (δ_R, δ_p)."""
        return delta[..., 3:], delta[..., :3]

    @torch.no_grad()
    def apply_knot_step_(self, delta: Tensor) -> None:
        d_R, d_p = self._split_step(delta.reshape(*self.batch_shape, self.num_knots, 6))
        self.rotation.apply_knot_step_(d_R)
        self.position.apply_knot_step_(d_p)

    def stepped_knot_tensors(self, delta: Tensor) -> tuple[Tensor, ...]:
        d_R, d_p = self._split_step(delta)
        return self.rotation.stepped_knot_tensors(d_R) + self.position.stepped_knot_tensors(d_p)

    # ---- growing and shrinking: both parts alike ------------------------------------------------
    def _check_resizable(self) -> None:
        self.rotation._check_resizable()
        self.position._check_resizable()

    def _checked_new_knots(self, knots: Any) -> tuple[Tensor, Tensor]:
        if isinstance(knots, (tuple, list)):
            if len(knots) != 2:
                raise ValueError(
                    f"SO3xR3 knots to append are (*B, n, 4, 4) matrices or a (rotations, positions) pair, "
                    f"got a sequence of {len(knots)}"
                )
            rotations, positions = knots
        else:
            knots = V.check_tensor(knots, "knots")
            V.check_knot_shape(knots, "knots", (4, 4), 0)
            V.check_finite(knots, "knots")
            V.check_transforms(knots, "knots")
            rotations, positions = knots[..., :3, :3], knots[..., :3, 3]
        R = self.rotation._checked_new_knots(rotations, "rotations")
        p = self.position._checked_new_knots(positions, "positions")
        if R.shape[-3] != p.shape[-2]:
            raise ValueError(f"rotations {tuple(R.shape)} and positions {tuple(p.shape)} must append the same number of knots")
        return R, p

    def _append_storage(self, knots: tuple[Tensor, Tensor]) -> int:
        # Both are validated before either part changes, so a bad argument leaves the spline as it was.
        R, p = knots
        self.rotation._append_storage(R)
        return self.position._append_storage(p)

    def _extend_storage(self, count: int, fill: str) -> None:
        self.rotation._extend_storage(count, fill)
        self.position._extend_storage(count, fill)

    def _drop_front_storage(self, count: int) -> None:
        self.rotation._drop_front_storage(count)
        self.position._drop_front_storage(count)
