"""pytorch-kinematics interop and joint-space robot trajectories.

    import torchspline as ts
    from torchspline import kinematics

    tf = kinematics.to_transform3d(se3_spline.evaluate(t, 0).value)   # (*B, M, 4, 4) -> Transform3d
    pos, quat = kinematics.to_pos_quat(T)                             # (*B, 3), (*B, 4) (w, x, y, z)

    chain = kinematics.load_arm6()                                    # the shipped 6-DOF arm, float64
    spline = ts.RdSpline(q_knots, order=5, dt=0.25)                   # joint angles (*B, N, 6)
    trajectory = kinematics.JointSpaceTrajectory(chain, spline)
    out = trajectory.evaluate(t, derivatives=2)
    out.joints.value, out.joints.velocity, out.joints.acceleration    # (*B, M, dof)
    out.pose                                                          # (*B, M, 4, 4) end effector
    out.twist                                                         # (*B, M, 6) body twist [v, ω]

Conventions are torchspline's (docs/conventions.md): poses are 4×4 [[R, p], [0, 1]] (link →
base), quaternions Hamilton (w, x, y, z) — also pytorch-kinematics' order —, and the end-effector
velocity is the SE(3) body twist ξ = [v, ω] with Ṫ = T ξ^, i.e. v = Rᵀ ṗ and ω = Rᵀ ω_base.

pytorch-kinematics facts this module relies on (checked numerically in tests/test_kinematics.py):

- ``Transform3d`` stores a flat (N, 4, 4) batch; the batch shape of our tensors is flattened on the
  way in and must be given back (``batch_shape``) on the way out.
- ``SerialChain.jacobian(q)`` is (N, 6, dof) with rows [linear; angular], both in the base frame:
  [ṗ; ω_base] = J q̇ for the end-effector origin p. The body twist is that rotated by Rᵀ.
- Chains are built in float32 whatever the data; URDF origins are even parsed in float32, so a
  chain moved to float64 carries float32-rounded offsets (exact for the shipped arm, whose offsets
  are float32-representable). :func:`load_serial_chain` builds and converts in one call.
- With ``q.requires_grad`` the forward kinematics uses pytorch-kinematics' analytic backward (the
  geometric Jacobian). It is first order only: the gradient it returns is not differentiable in q
  (``create_graph=True`` on a pose loss gives a q-gradient without a graph, and second derivatives
  of mixed expressions miss the terms through it). For Hessians use pytorch-kinematics'
  ``chain.forward_kinematics_tensor(q, analytical_grad=False)`` directly.

This module imports pytorch_kinematics, so it is not imported by ``import torchspline``.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import pytorch_kinematics as pk
import torch
from torch import Tensor, nn

from . import _validation as V
from .lie import se3, so3
from .splines import RdSpline, SplineEvaluation, UniformSpline

ARM6_URDF = Path(__file__).resolve().parent / "robots" / "arm6.urdf"
"""The shipped 6-DOF revolute arm (UR-like: base yaw, shoulder, elbow, three wrist joints)."""
ARM6_END_LINK = "tool0"

__all__ = [
    "ARM6_URDF",
    "ARM6_END_LINK",
    "to_transform3d",
    "from_transform3d",
    "to_pos_quat",
    "from_pos_quat",
    "load_serial_chain",
    "load_arm6",
    "forward_kinematics",
    "end_effector_twist",
    "JointSpaceTrajectory",
    "JointTrajectoryEvaluation",
]


# ---- transforms -------------------------------------------------------------------------------


def to_transform3d(T: Tensor) -> pk.Transform3d:
    """SE(3) matrices (*B, 4, 4) or rotations (*B, 3, 3) → a ``pytorch_kinematics.Transform3d``.

    Transform3d holds a flat batch, so the result has len ∏B (1 for a single matrix): pass
    ``T.shape[:-2]`` to :func:`from_transform3d` to get the shape back. Rotations become transforms
    with zero translation. The matrices are checked to be on the manifold (see
    :func:`torchspline.manifold_tolerance`); the data is shared, not copied, where possible, and
    gradients flow through ``get_matrix()``.
    """
    T = V.check_tensor(T, "T")
    if T.ndim < 2 or tuple(T.shape[-2:]) not in ((4, 4), (3, 3)):
        raise ValueError(f"T must be SE(3) matrices (*B, 4, 4) or rotations (*B, 3, 3), got shape {tuple(T.shape)}")
    V.check_finite(T.detach(), "T")
    if T.shape[-1] == 3:
        V.check_rotations(T.detach(), "T")
        T = se3.from_rotation_translation(T, T.new_zeros(T.shape[:-1]))
    else:
        V.check_transforms(T.detach(), "T")
    return pk.Transform3d(matrix=T.reshape(-1, 4, 4))


def from_transform3d(tf: pk.Transform3d, batch_shape: tuple[int, ...] | torch.Size | None = None) -> Tensor:
    """The (N, 4, 4) matrices of a ``Transform3d``, or (*batch_shape, 4, 4) when ``batch_shape`` is
    given (∏batch_shape must equal N; ``()`` for a single transform)."""
    if not isinstance(tf, pk.Transform3d):
        raise TypeError(f"tf must be a pytorch_kinematics.Transform3d, got {type(tf).__name__}")
    M = tf.get_matrix()
    if batch_shape is None:
        return M
    batch_shape = tuple(batch_shape)
    if any(not isinstance(n, int) or n < 0 for n in batch_shape):
        raise ValueError(f"batch_shape must be a tuple of non-negative ints, got {batch_shape!r}")
    if torch.Size(batch_shape).numel() != M.shape[0]:
        raise ValueError(
            f"batch_shape {batch_shape} holds {torch.Size(batch_shape).numel()} transforms, the Transform3d has {M.shape[0]}"
        )
    return M.reshape(*batch_shape, 4, 4)


def to_pos_quat(T: Tensor) -> tuple[Tensor, Tensor]:
    """SE(3) matrices (*B, 4, 4) → (position (*B, 3), unit quaternion (*B, 4) (w, x, y, z), w ≥ 0)."""
    T = V.check_tensor(T, "T")
    so3.check_trailing(T, (4, 4), "T")
    V.check_finite(T.detach(), "T")
    V.check_transforms(T.detach(), "T")
    return T[..., :3, 3], so3.to_quaternion(T[..., :3, :3])


def from_pos_quat(pos: Tensor, quat: Tensor) -> Tensor:
    """Position (*B, 3) and quaternion (*B, 4) (w, x, y, z) → SE(3) matrices (*B, 4, 4).

    The batch shapes broadcast; quaternions are normalized (q and −q give the same matrix), so
    they must be nonzero.
    """
    pos, quat = V.check_tensor(pos, "pos"), V.check_tensor(quat, "quat")
    so3.check_trailing(pos, (3,), "pos")
    so3.check_trailing(quat, (4,), "quat")
    V.check_placement(quat, "quat", pos.dtype, pos.device, "pos")
    try:
        batch = torch.broadcast_shapes(pos.shape[:-1], quat.shape[:-1])
    except RuntimeError:
        raise ValueError(f"the batch shapes of pos {tuple(pos.shape)} and quat {tuple(quat.shape)} do not broadcast") from None
    V.check_finite(pos.detach(), "pos")
    V.check_finite(quat.detach(), "quat")
    if quat.numel() and float(torch.linalg.vector_norm(quat.detach(), dim=-1).min()) < 1e-8:
        raise ValueError("quat contains a zero (or near-zero, norm < 1e-8) quaternion")
    R = so3.from_quaternion(quat).expand(*batch, 3, 3)
    return se3.from_rotation_translation(R, pos.expand(*batch, 3))


# ---- chains -------------------------------------------------------------------------------------


def load_serial_chain(
    urdf: str | Path | bytes,
    end_link_name: str,
    root_link_name: str = "",
    dtype: torch.dtype = torch.float64,
    device: torch.device | str = "cpu",
) -> pk.SerialChain:
    """A ``pytorch_kinematics.SerialChain`` from a URDF file path or URDF text, in ``dtype``.

    pytorch-kinematics always builds in float32 (and parses the URDF origins in float32); the chain
    is converted to ``dtype`` / ``device`` afterwards.
    """
    if isinstance(urdf, Path) or (isinstance(urdf, str) and not urdf.lstrip().startswith("<")):
        urdf = Path(urdf).read_bytes()
    try:
        chain = pk.build_serial_chain_from_urdf(urdf, end_link_name, root_link_name)
    except KeyError as e:  # pytorch-kinematics looks links up in a dict
        raise ValueError(
            f"the URDF has no link named {e.args[0]!r} (end_link_name = {end_link_name!r}, root_link_name = {root_link_name!r})"
        ) from None
    except SyntaxError as e:  # includes lxml's XMLSyntaxError
        raise ValueError(f"the URDF is not well-formed XML: {e}") from None
    except (UnboundLocalError, IndexError, AttributeError) as e:  # e.g. a <robot> without links or joints
        raise ValueError(f"could not build a serial chain from the URDF (no links or joints?): {type(e).__name__}: {e}") from None
    return chain.to(dtype=dtype, device=device)


def load_arm6(dtype: torch.dtype = torch.float64, device: torch.device | str = "cpu") -> pk.SerialChain:
    """The shipped 6-DOF arm (:data:`ARM6_URDF`) from ``base_link`` to ``tool0``.

    Joints: shoulder_pan (z), shoulder_lift (y), elbow (y), wrist_1 (y), wrist_2 (z), wrist_3 (y),
    with position and velocity limits (``chain.get_joint_limits()``, ``get_joint_velocity_limits()``).
    """
    return load_serial_chain(ARM6_URDF, ARM6_END_LINK, dtype=dtype, device=device)


def _check_joints(chain: pk.SerialChain, q: Tensor, name: str) -> None:
    if not isinstance(chain, pk.SerialChain):
        raise TypeError(f"chain must be a pytorch_kinematics.SerialChain, got {type(chain).__name__}")
    V.check_tensor(q, name)
    if q.ndim < 1 or q.shape[-1] != chain.n_joints:
        raise ValueError(
            f"{name} must have shape (..., {chain.n_joints}) for a chain with {chain.n_joints} joints, got {tuple(q.shape)}"
        )
    _check_placement(chain, q.dtype, q.device, name)


def _check_placement(chain: pk.SerialChain, dtype: torch.dtype, device: torch.device, name: str) -> None:
    """The chain must have the dtype and device of the tensors it is applied to."""
    if dtype != chain.dtype:
        raise ValueError(
            f"{name} is {dtype} but the chain is {chain.dtype}: convert the chain with "
            f"chain.to(dtype={dtype}) or build it with load_serial_chain(..., dtype=...) "
            "(pytorch-kinematics builds chains in float32)"
        )
    if not _same_device(device, chain.device):
        raise ValueError(f"{name} is on {device} but the chain is on {chain.device}")


def _same_device(a: torch.device | str, b: torch.device | str) -> bool:
    """pytorch-kinematics keeps the device as given ("cuda"); tensors report "cuda:0"."""
    a, b = torch.device(a), torch.device(b)
    return a.type == b.type and (a.index is None or b.index is None or a.index == b.index)


def forward_kinematics(chain: pk.SerialChain, q: Tensor) -> Tensor:
    """End-effector poses (..., 4, 4) (end link → chain root) of joint angles q (..., dof).

    The batch dimensions are flattened for ``chain.forward_kinematics`` and restored; q must have
    the chain's dtype and device. Differentiable in q (first order, see the module notes).
    """
    _check_joints(chain, q, "q")
    batch = q.shape[:-1]
    T = chain.forward_kinematics(q.reshape(-1, q.shape[-1])).get_matrix()
    return T.reshape(*batch, 4, 4)


def end_effector_twist(chain: pk.SerialChain, q: Tensor, qd: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """End-effector pose and velocity from joint angles and joint velocities (..., dof).

    Returns ``(pose, twist, base_velocity)``:

    - pose (..., 4, 4): T = [[R, p], [0, 1]], end link → base;
    - twist (..., 6): the body twist ξ = [v, ω] with Ṫ = T ξ^ (torchspline's SE(3) velocity),
      v = Rᵀ ṗ, ω = Rᵀ ω_base;
    - base_velocity (..., 6): [ṗ, ω_base] = J q̇, pytorch-kinematics' geometric Jacobian (base
      frame, end-effector origin). The spatial twist of Ṫ = ξ_s^ T is Adj_T ξ = [ṗ − ω_base × p, ω_base].

    One forward-kinematics pass serves pose and Jacobian. Differentiable in q and qd (first order).
    """
    _check_joints(chain, q, "q")
    _check_joints(chain, qd, "qd")
    if qd.shape != q.shape:
        raise ValueError(f"qd must have the shape of q {tuple(q.shape)}, got {tuple(qd.shape)}")
    batch, dof = q.shape[:-1], q.shape[-1]
    J, T = chain.jacobian(q.reshape(-1, dof), ret_eef_pose=True)  # (n, 6, dof), (n, 4, 4)
    base_velocity = (J @ qd.reshape(-1, dof, 1)).squeeze(-1)  # (n, 6) [ṗ, ω_base]
    Rt = T[:, :3, :3].transpose(-1, -2)
    # Rᵀ applied to both halves at once: [v, ω] = blockdiag(Rᵀ, Rᵀ) [ṗ, ω_base].
    twist = (Rt.unsqueeze(1) @ base_velocity.reshape(-1, 2, 3, 1)).reshape(-1, 6)
    return T.reshape(*batch, 4, 4), twist.reshape(*batch, 6), base_velocity.reshape(*batch, 6)


# ---- joint-space trajectories -----------------------------------------------------------------


@dataclass(frozen=True)
class JointTrajectoryEvaluation:
    """Result of :meth:`JointSpaceTrajectory.evaluate`; *B the batch shape, M the query times.

    joints: the joint-space :class:`SplineEvaluation`: value q, velocity q̇, acceleration q̈
        (*B, M, dof), rad, rad/s, rad/s² (None when not requested).
    pose: (*B, M, 4, 4) end-effector pose (end link → base).
    twist: (*B, M, 6) end-effector body twist [v, ω] (Ṫ = T ξ^); None when derivatives = 0.
    base_velocity: (*B, M, 6) [ṗ, ω] in the base frame (= J q̇); None when derivatives = 0.
    """

    joints: SplineEvaluation
    pose: Tensor
    twist: Tensor | None = None
    base_velocity: Tensor | None = None


class JointSpaceTrajectory(nn.Module):
    """A joint-space trajectory of a serial robot: an :class:`RdSpline` of joint angles mapped
    through a ``pytorch_kinematics.SerialChain``.

    Args:
        chain: the robot, with the spline's dtype and device (see :func:`load_serial_chain`).
        spline: an ``RdSpline`` with knots (*B, N, dof), dof = ``chain.n_joints``, in the order of
            ``chain.get_joint_parameter_names()``. It is a submodule: its trainable ``delta`` is in
            ``self.parameters()``, and every output is differentiable w.r.t. it.

    The chain is not a torch module: ``trajectory.to(dtype/device)`` moves the spline and the limit
    buffers but not the chain (convert it with ``chain.to(...)`` too; a mismatch raises on evaluate).
    End-effector acceleration is not computed (it needs J̇).
    """

    def __init__(self, chain: pk.SerialChain, spline: RdSpline) -> None:
        super().__init__()
        if not isinstance(chain, pk.SerialChain):
            raise TypeError(f"chain must be a pytorch_kinematics.SerialChain, got {type(chain).__name__}")
        if not isinstance(spline, UniformSpline) or not spline.kind.euclidean:  # a type check: any R^d spline
            raise TypeError(f"spline must be a torchspline.RdSpline of joint angles, got {type(spline).__name__}")
        if spline.tangent_dim != chain.n_joints:
            raise ValueError(
                f"the spline has d = {spline.tangent_dim} but the chain has {chain.n_joints} joints "
                f"({', '.join(chain.get_joint_parameter_names())})"
            )
        _check_placement(chain, spline.dtype, spline.device, "the spline")
        self.chain = chain
        self.spline = spline
        low, high = chain.get_joint_limits()
        _, v_high = chain.get_joint_velocity_limits()
        # Joints without limits in the URDF get ±inf from pytorch-kinematics.
        self.register_buffer("position_lower", torch.tensor(low, dtype=spline.dtype, device=spline.device), persistent=False)
        self.register_buffer("position_upper", torch.tensor(high, dtype=spline.dtype, device=spline.device), persistent=False)
        self.register_buffer("velocity_limit", torch.tensor(v_high, dtype=spline.dtype, device=spline.device), persistent=False)

    @property
    def dof(self) -> int:
        return self.chain.n_joints

    @property
    def joint_names(self) -> list[str]:
        return list(self.chain.get_joint_parameter_names())

    @property
    def t0(self) -> float:
        return self.spline.t0

    @property
    def t_max(self) -> float:
        return self.spline.t_max

    @property
    def dt(self) -> float:
        return self.spline.dt

    def evaluate(self, t: Tensor, derivatives: int = 1) -> JointTrajectoryEvaluation:
        """Joint motion and end-effector pose (and body twist for derivatives ≥ 1) at times t.

        t: (M,) shared or (*B, M) per trajectory, as for :meth:`RdSpline.evaluate`.
        derivatives: 0 (q, pose), 1 (+ q̇, twist, base velocity), 2 (+ q̈).
        """
        V.check_derivatives(derivatives, 2)
        joints = self.spline.evaluate(t, derivatives=derivatives)
        if derivatives == 0:
            return JointTrajectoryEvaluation(joints, forward_kinematics(self.chain, joints.value))
        assert joints.velocity is not None  # evaluated with derivatives >= 1
        pose, twist, base_velocity = end_effector_twist(self.chain, joints.value, joints.velocity)
        return JointTrajectoryEvaluation(joints, pose, twist, base_velocity)

    def forward(self, t: Tensor, derivatives: int = 1) -> JointTrajectoryEvaluation:
        """Same as :meth:`evaluate`."""
        return self.evaluate(t, derivatives)

    def extra_repr(self) -> str:
        return f"dof={self.dof}, joints={self.joint_names}"
