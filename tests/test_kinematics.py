"""torchspline.kinematics: pytorch-kinematics interop (Transform3d, quaternions) and joint-space
trajectories through the shipped arm (forward kinematics, body twist, gradients, input checks)."""

from __future__ import annotations

import xml.etree.ElementTree as ET

import pytest
import pytorch_kinematics as pk
import torch

import torchspline as ts
from tests.conftest import single_threaded
from torchspline import kinematics

BATCHES = [(), (5,), (2, 3)]


@pytest.fixture(scope="module", autouse=True)
def _single_thread():
    with single_threaded():
        yield


@pytest.fixture(scope="module")
def arm():
    return kinematics.load_arm6(dtype=torch.float64)


def random_poses(batch, dtype=torch.float64, seed=0):
    g = torch.Generator().manual_seed(seed)
    xi = torch.randn(*batch, 6, generator=g, dtype=torch.float64) * torch.tensor([1, 1, 1, 1.5, 1.5, 1.5], dtype=torch.float64)
    return ts.se3.exp(xi).to(dtype)


def random_trajectory(arm, batch=(), num_knots=12, order=5, seed=0, trainable=False):
    """Joint angles: a random walk around the home pose of train.robot_reach (well inside the limits)."""
    g = torch.Generator().manual_seed(seed)
    home = torch.tensor([0.0, 0.3, 1.5, 1.2, 0.0, 0.0], dtype=torch.float64)
    knots = home + 0.4 * torch.randn(*batch, num_knots, 6, generator=g, dtype=torch.float64).cumsum(-2) / num_knots**0.5
    spline = ts.RdSpline(knots, order=order, dt=0.3, t0=0.5, trainable=trainable)
    return kinematics.JointSpaceTrajectory(arm, spline)


def interior_times(trajectory, count, seed, margin):
    g = torch.Generator().manual_seed(seed)
    span = trajectory.t_max - trajectory.t0 - 2 * margin
    return trajectory.t0 + margin + span * torch.rand(count, generator=g, dtype=torch.float64)


# ---- Transform3d and quaternions ----------------------------------------------------------------


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("batch", BATCHES)
def test_transform3d_round_trip_is_exact(batch, dtype):
    T = random_poses(batch, dtype)
    tf = kinematics.to_transform3d(T)
    assert isinstance(tf, pk.Transform3d) and len(tf) == max(1, torch.Size(batch).numel()) and tf.dtype == dtype
    assert torch.equal(kinematics.from_transform3d(tf, T.shape[:-2]), T)
    assert kinematics.from_transform3d(tf).shape == (len(tf), 4, 4)
    # pytorch-kinematics applies the matrix to column vectors exactly as we do: p' = R p + t.
    points = torch.randn(len(tf), 7, 3, dtype=dtype, generator=torch.Generator().manual_seed(1))
    flat = T.reshape(-1, 4, 4)
    expected = points @ flat[:, :3, :3].transpose(-1, -2) + flat[:, None, :3, 3]
    torch.testing.assert_close(tf.transform_points(points), expected)


def test_transform3d_of_rotations_and_gradient():
    R = ts.so3.exp(torch.randn(2, 3, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(2)))
    M = kinematics.from_transform3d(kinematics.to_transform3d(R), (2, 3))
    assert torch.equal(M[..., :3, :3], R) and torch.equal(M[..., :3, 3], torch.zeros(2, 3, 3, dtype=torch.float64))
    assert torch.equal(M[..., 3, :], torch.tensor([0.0, 0, 0, 1], dtype=torch.float64).expand(2, 3, 4))
    # The Transform3d shares the graph: gradients flow back to the SE(3) input.
    xi = torch.randn(4, 6, dtype=torch.float64, requires_grad=True)
    kinematics.to_transform3d(ts.se3.exp(xi)).get_matrix()[:, :3, 3].sum().backward()
    assert xi.grad is not None and xi.grad.abs().sum() > 0


@pytest.mark.parametrize("batch", BATCHES)
def test_quaternions_agree_with_pytorch_kinematics(batch):
    T = random_poses(batch, seed=3)
    pos, quat = kinematics.to_pos_quat(T)
    assert pos.shape == (*batch, 3) and quat.shape == (*batch, 4)
    assert torch.equal(pos, T[..., :3, 3])
    assert bool((quat[..., 0] >= 0).all())
    # pytorch-kinematics' own conversions (independent code), equal up to the sign q ~ -q.
    theirs = pk.matrix_to_quaternion(T[..., :3, :3])
    sign = torch.where((theirs * quat).sum(-1, keepdim=True) < 0, -1.0, 1.0).to(quat.dtype)
    torch.testing.assert_close(quat, sign * theirs, atol=1e-12, rtol=0)
    torch.testing.assert_close(pk.quaternion_to_matrix(quat), T[..., :3, :3], atol=1e-12, rtol=0)
    # Round trip, and Transform3d's own (rot=quaternion, pos=...) constructor.
    torch.testing.assert_close(kinematics.from_pos_quat(pos, quat), T, atol=1e-12, rtol=0)
    built = pk.Transform3d(rot=quat.reshape(-1, 4), pos=pos.reshape(-1, 3), dtype=torch.float64)
    torch.testing.assert_close(kinematics.from_transform3d(built, batch), T, atol=1e-12, rtol=0)


def test_quaternion_edge_cases():
    # Angles 0 and near/at π, where naive extractions lose precision; -q and scaled q give the same pose.
    axis = torch.tensor([0.6, -0.48, 0.64], dtype=torch.float64)
    angles = torch.tensor([0.0, 1e-7, torch.pi - 1e-6, torch.pi], dtype=torch.float64)
    R = ts.so3.exp(angles[:, None] * axis)
    T = ts.se3.from_rotation_translation(R, torch.arange(12.0, dtype=torch.float64).reshape(4, 3))
    pos, quat = kinematics.to_pos_quat(T)
    torch.testing.assert_close(kinematics.from_pos_quat(pos, quat), T, atol=1e-12, rtol=0)
    torch.testing.assert_close(kinematics.from_pos_quat(pos, -3.0 * quat), T, atol=1e-12, rtol=0)
    # Broadcasting: one quaternion for many positions.
    out = kinematics.from_pos_quat(pos, quat[1])
    assert out.shape == (4, 4, 4) and torch.equal(out[:, :3, 3], pos)


# ---- the shipped arm ---------------------------------------------------------------------------


def _rpy_matrix(rpy):
    """URDF fixed-axis roll-pitch-yaw: R = Rz(yaw) Ry(pitch) Rx(roll)."""
    r, p, y = (torch.tensor(v, dtype=torch.float64) for v in rpy)
    e = torch.eye(3, dtype=torch.float64)
    return ts.so3.exp(y * e[2]) @ ts.so3.exp(p * e[1]) @ ts.so3.exp(r * e[0])


def _fk_by_hand(urdf_path, q):
    """Compose the URDF's joint transforms from base_link to tool0 with our own SE(3) code:
    T = Π_j Trans(xyz_j) Rot(rpy_j) Rot(axis_j, q_j) (fixed joints: no rotation)."""
    joints = {j.find("parent").get("link"): j for j in ET.parse(urdf_path).getroot().iter("joint")}
    T = torch.eye(4, dtype=torch.float64).expand(*q.shape[:-1], 4, 4)
    link, i = "base_link", 0
    while link in joints:
        joint = joints[link]
        origin = joint.find("origin")
        xyz = [float(v) for v in origin.get("xyz").split()]
        rpy = [float(v) for v in origin.get("rpy", "0 0 0").split()]
        offset = ts.se3.from_rotation_translation(_rpy_matrix(rpy), torch.tensor(xyz, dtype=torch.float64))
        T = T @ offset
        if joint.get("type") != "fixed":
            axis = torch.tensor([float(v) for v in joint.find("axis").get("xyz").split()], dtype=torch.float64)
            R = ts.so3.exp(q[..., i, None] * axis)
            T = T @ ts.se3.from_rotation_translation(R, torch.zeros(*q.shape[:-1], 3, dtype=torch.float64))
            i += 1
        link = joint.find("child").get("link")
    assert link == kinematics.ARM6_END_LINK and i == 6
    return T


def test_arm6_forward_kinematics_matches_urdf_by_hand(arm):
    assert arm.dtype == torch.float64 and arm.n_joints == 6
    # q = 0: the arm points straight up; the offsets (float32-exact) add up to these numbers exactly.
    T0 = kinematics.forward_kinematics(arm, torch.zeros(6, dtype=torch.float64))
    expected = torch.eye(4, dtype=torch.float64)
    expected[1, 3], expected[2, 3] = 0.125 - 0.09375 + 0.09375 + 0.078125, 0.09375 + 0.4375 + 0.390625 + 0.09375
    assert torch.equal(T0, expected)
    q = torch.rand(4, 5, 6, dtype=torch.float64, generator=torch.Generator().manual_seed(4)) * 5 - 2.5
    T = kinematics.forward_kinematics(arm, q)
    assert T.shape == (4, 5, 4, 4)
    torch.testing.assert_close(T, _fk_by_hand(kinematics.ARM6_URDF, q), atol=1e-12, rtol=0)


def test_arm6_limits_and_loading(arm):
    low, high = arm.get_joint_limits()
    assert low == [-3.0, -2.0, -2.75, -3.0, -3.0, -3.0] and high == [3.0, 2.0, 2.75, 3.0, 3.0, 3.0]
    assert arm.get_joint_velocity_limits()[1] == [1.5, 1.5, 2.0, 3.0, 3.0, 3.0]
    trajectory = random_trajectory(arm)
    assert trajectory.position_upper.tolist() == high and trajectory.velocity_limit.tolist() == [1.5, 1.5, 2.0, 3.0, 3.0, 3.0]
    assert trajectory.joint_names == [
        "shoulder_pan_joint",
        "shoulder_lift_joint",
        "elbow_joint",
        "wrist_1_joint",
        "wrist_2_joint",
        "wrist_3_joint",
    ]
    # From URDF text instead of a path; float32 by request.
    chain32 = kinematics.load_serial_chain(kinematics.ARM6_URDF.read_text(), "tool0", dtype=torch.float32)
    q = torch.full((6,), 0.3)
    torch.testing.assert_close(
        kinematics.forward_kinematics(chain32, q), kinematics.forward_kinematics(arm, q.double()).float(), atol=1e-6, rtol=0
    )


# ---- joint-space trajectories ------------------------------------------------------------------


def test_evaluate_shapes_and_pose_paths(arm):
    trajectory = random_trajectory(arm, batch=(2, 3))
    t = torch.linspace(trajectory.t0, trajectory.t_max, 7, dtype=torch.float64)
    out0, out2 = trajectory.evaluate(t, derivatives=0), trajectory.evaluate(t, derivatives=2)
    assert out0.pose.shape == (2, 3, 7, 4, 4) and out0.twist is None and out0.joints.velocity is None
    assert out2.joints.acceleration.shape == (2, 3, 7, 6)
    assert out2.twist.shape == (2, 3, 7, 6) and out2.base_velocity.shape == (2, 3, 7, 6)
    # The pose from chain.forward_kinematics (derivatives=0) and from chain.jacobian(ret_eef_pose=True).
    torch.testing.assert_close(out2.pose, out0.pose, atol=1e-14, rtol=0)
    q = trajectory.spline.evaluate(t, 0).value
    torch.testing.assert_close(out0.pose, kinematics.forward_kinematics(arm, q), atol=0, rtol=0)
    # Per-trajectory times (*B, M).
    t_each = t.expand(2, 3, 7) + 0.01 * torch.arange(3, dtype=torch.float64)[:, None]
    assert trajectory(t_each.clamp(max=trajectory.t_max)).pose.shape == (2, 3, 7, 4, 4)


def test_body_twist_matches_se3_finite_differences(arm):
    """ξ from J q̇ against Log(T(t-h)⁻¹ T(t+h)) / 2h, float64, h = 1e-5, at 400 random times.

    Measured: max |error| 5.6e-10, max relative error ‖error‖ / ‖ξ‖ 3.0e-9. It is the truncation of
    the difference quotient: it scales as h² (5.6e-6 at h = 1e-3, 5.6e-8 at 1e-4).
    """
    trajectory = random_trajectory(arm, batch=(2,), seed=5)
    h = 1e-5
    t = interior_times(trajectory, 200, seed=6, margin=2 * h)
    out = trajectory.evaluate(t, derivatives=1)
    T_minus = trajectory.evaluate(t - h, derivatives=0).pose
    T_plus = trajectory.evaluate(t + h, derivatives=0).pose
    fd = ts.se3.log(ts.se3.inverse(T_minus) @ T_plus) / (2 * h)
    error = (out.twist - fd).norm(dim=-1)
    speed = out.twist.norm(dim=-1)
    max_abs, max_rel = float((out.twist - fd).abs().max()), float((error / speed).max())
    print(
        f"\nFK body twist vs SE(3) central differences (h={h:g}, {t.numel() * 2} queries): "
        f"max |error| {max_abs:.3g}, max relative {max_rel:.3g}, max |ξ| {float(speed.max()):.3g}"
    )
    assert float(speed.min()) > 0.05  # the check is not vacuous: the arm moves at every query
    assert max_rel < 1e-6
    # Base-frame velocity [ṗ, ω_base]: ṗ by central differences of positions, ω_base = R ω_body.
    p_dot = (T_plus[..., :3, 3] - T_minus[..., :3, 3]) / (2 * h)
    torch.testing.assert_close(out.base_velocity[..., :3], p_dot, atol=1e-8, rtol=0)
    omega_base = (out.pose[..., :3, :3] @ out.twist[..., 3:, None]).squeeze(-1)
    torch.testing.assert_close(out.base_velocity[..., 3:], omega_base, atol=1e-12, rtol=0)
    # Our body twist is not pytorch-kinematics' base-frame one (the arm is rotated): the conversion matters.
    assert float((out.twist - out.base_velocity).abs().max()) > 0.1


def test_gradients_reach_the_spline_and_match_finite_differences(arm):
    trajectory = random_trajectory(arm, seed=7, trainable=True)
    delta = trajectory.spline.delta
    t = interior_times(trajectory, 9, seed=8, margin=0.01)
    target = random_poses((9,), seed=9)

    def loss():
        out = trajectory.evaluate(t, derivatives=1)
        position = (out.pose[..., :3, 3] - target[..., :3, 3]).square().sum()
        rotation = ts.so3.log(target[..., :3, :3].transpose(-1, -2) @ out.pose[..., :3, :3]).square().sum()
        return position + rotation + 0.1 * out.twist.square().sum()  # the twist: gradient through J(q)

    loss().backward()
    grad = delta.grad.clone()
    assert grad.abs().max() > 1e-3
    active = grad.abs().flatten().topk(3).indices.tolist() + [grad.numel() // 2]
    h = 1e-6
    for index in active:
        n, j = divmod(index, 6)
        with torch.no_grad():
            delta[n, j] += h
            f_plus = float(loss())
            delta[n, j] -= 2 * h
            f_minus = float(loss())
            delta[n, j] += h
        fd = (f_plus - f_minus) / (2 * h)
        assert abs(fd - float(grad[n, j])) <= 1e-6 * max(1.0, abs(fd)), (index, fd, float(grad[n, j]))


# ---- input checks ---------------------------------------------------------------------------------


def test_transform_input_errors():
    T = random_poses((3,))
    with pytest.raises(ValueError, match="shape"):
        kinematics.to_transform3d(T[..., :3, :])
    with pytest.raises(ValueError, match="not rotation matrices"):
        kinematics.to_transform3d(2.0 * T[..., :3, :3])
    bad = T.clone()
    bad[0, 3, 0] = 0.5
    with pytest.raises(ValueError, match="last row"):
        kinematics.to_transform3d(bad)
    bad = T.clone()
    bad[1, 0, 3] = float("nan")
    with pytest.raises(ValueError, match="non-finite"):
        kinematics.to_pos_quat(bad)
    with pytest.raises(TypeError, match="float32 or float64"):
        kinematics.to_transform3d(T.to(torch.int64))
    with pytest.raises(ValueError, match="holds 4 transforms"):
        kinematics.from_transform3d(kinematics.to_transform3d(T), (2, 2))
    with pytest.raises(TypeError, match="Transform3d"):
        kinematics.from_transform3d(T, (3,))
    with pytest.raises(ValueError, match=r"\(\.\.\., 4, 4\)"):
        kinematics.to_pos_quat(T[..., :3, :3])
    pos, quat = kinematics.to_pos_quat(T)
    with pytest.raises(ValueError, match="zero"):
        kinematics.from_pos_quat(pos, torch.zeros_like(quat))
    with pytest.raises(ValueError, match="do not broadcast"):
        kinematics.from_pos_quat(pos, quat[:2])
    with pytest.raises(ValueError, match=r"\(\.\.\., 4\)"):
        kinematics.from_pos_quat(pos, quat[..., :3])
    with pytest.raises(TypeError, match="same dtype"):
        kinematics.from_pos_quat(pos, quat.float())


def test_kinematics_input_errors(arm):
    q = torch.zeros(4, 6, dtype=torch.float64)
    with pytest.raises(ValueError, match=r"\(\.\.\., 6\)"):
        kinematics.forward_kinematics(arm, q[:, :5])
    with pytest.raises(ValueError, match="chain is torch.float64"):
        kinematics.forward_kinematics(arm, q.float())
    with pytest.raises(TypeError, match="SerialChain"):
        kinematics.forward_kinematics("arm", q)
    with pytest.raises(ValueError, match="qd must have the shape"):
        kinematics.end_effector_twist(arm, q, q[:2])
    spline = ts.RdSpline(torch.zeros(8, 6, dtype=torch.float64), order=4)
    with pytest.raises(ValueError, match="d = 5"):
        kinematics.JointSpaceTrajectory(arm, ts.RdSpline(torch.zeros(8, 5, dtype=torch.float64), order=4))
    with pytest.raises(ValueError, match="the spline is torch.float32"):
        kinematics.JointSpaceTrajectory(arm, ts.RdSpline(torch.zeros(8, 6), order=4))
    with pytest.raises(TypeError, match="RdSpline"):
        kinematics.JointSpaceTrajectory(arm, ts.SO3Spline(torch.eye(3, dtype=torch.float64).expand(8, 3, 3), order=4))
    trajectory = kinematics.JointSpaceTrajectory(arm, spline)
    with pytest.raises(ValueError, match="derivatives"):
        trajectory.evaluate(torch.tensor([0.5], dtype=torch.float64), derivatives=3)
    with pytest.raises(ValueError, match="query times"):
        trajectory.evaluate(torch.tensor([trajectory.t_max + 1.0], dtype=torch.float64))
