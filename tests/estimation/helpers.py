"""Shared builders for the estimation tests: random splines of every kind, left knot perturbations,
measurements of every residual type that are deliberately NOT the truth (so residuals are large),
finite-difference Jacobians, and noise-free / noisy synthetic IMU + pose data.

Everything here is an independent oracle: it uses only the spline's public evaluation and the Lie
group functions (exp, log), never the residual classes' Jacobian code.
"""

from __future__ import annotations

import torch

import torchspline as ts
import torchspline.estimation as est

F64 = torch.float64
TANGENT = {"rd": 3, "so3": 3, "se3": 6, "so3xr3": 6, "se2": 3, "so2": 1}
SPLINE_CLASSES = {
    "rd": ts.RdSpline,
    "so3": ts.SO3Spline,
    "se3": ts.SE3Spline,
    "so3xr3": ts.SO3xR3Spline,
    "se2": ts.SE2Spline,
    "so2": ts.SO2Spline,
}
PLANAR = ("se2", "so2")

# Every residual class and the spline kinds it supports (checked against `cls.kinds` in the tests).
RESIDUAL_CLASSES = {
    "orientation": est.OrientationResidual,
    "position": est.PositionResidual,
    "pose": est.PoseResidual,
    "velocity": est.VelocityResidual,
    "acceleration": est.AccelerationResidual,
    "gyroscope": est.GyroscopeResidual,
    "accelerometer": est.AccelerometerResidual,
}
SUPPORTED = {
    "orientation": ("so3", "se3", "so3xr3", "se2", "so2"),
    "position": ("rd", "se3", "so3xr3", "se2"),
    "pose": ("rd", "so3", "se3", "so3xr3", "se2", "so2"),
    "velocity": ("rd", "so3", "se3", "so3xr3", "se2", "so2"),
    "acceleration": ("rd", "so3", "se3", "so3xr3", "se2", "so2"),
    "gyroscope": ("so3", "se3", "so3xr3", "se2", "so2"),
    "accelerometer": ("se3", "so3xr3"),  # the specific force of 3-D rigid motion
}
CASES = [(name, kind) for name, kinds in SUPPORTED.items() for kind in kinds]
GRAVITY = torch.tensor([0.2, -0.1, 9.8], dtype=F64)


# ---- splines -------------------------------------------------------------------------------------
def random_rotation_walk(num_knots, generator, step=0.4):
    """Rotations whose consecutive relative rotations have angle ≈ ``step`` (random axes)."""
    R = [ts.so3.exp(torch.randn(3, generator=generator, dtype=F64) * 2.0)]
    for _ in range(num_knots - 1):
        axis = torch.nn.functional.normalize(torch.randn(3, generator=generator, dtype=F64), dim=0)
        angle = step * (0.75 + 0.5 * torch.rand((), generator=generator, dtype=F64))
        R.append(R[-1] @ ts.so3.exp(angle * axis))
    return torch.stack(R)


def random_planar_walk(num_knots, generator, step=0.4):
    """Planar rotations whose consecutive relative angles are ±``step`` · [0.75, 1.25] (random signs)."""
    start = torch.randn(1, 1, generator=generator, dtype=F64) * 2.0
    sign = torch.where(torch.rand(num_knots - 1, 1, generator=generator, dtype=F64) < 0.5, -1.0, 1.0).to(F64)
    angle = sign * step * (0.75 + 0.5 * torch.rand(num_knots - 1, 1, generator=generator, dtype=F64))
    R = [ts.so2.exp(start[0])]
    for n in range(num_knots - 1):
        R.append(R[-1] @ ts.so2.exp(angle[n]))
    return torch.stack(R)


def random_knots(kind, num_knots, seed=0, rot_step=0.4, pos_step=0.5, dim=3):
    """Knot tensors (the spline constructor's positional arguments) of a random walk."""
    g = torch.Generator().manual_seed(seed)
    if kind == "rd":
        return ((torch.randn(num_knots, dim, generator=g, dtype=F64) * pos_step).cumsum(0),)
    if kind in PLANAR:
        R = random_planar_walk(num_knots, g, rot_step)
        if kind == "so2":
            return (R,)
        p = (torch.randn(num_knots, 2, generator=g, dtype=F64) * pos_step).cumsum(0)
        return (ts.se2.from_rotation_translation(R, p),)
    R = random_rotation_walk(num_knots, g, rot_step)
    if kind == "so3":
        return (R,)
    p = (torch.randn(num_knots, 3, generator=g, dtype=F64) * pos_step).cumsum(0)
    if kind == "se3":
        return (ts.se3.from_rotation_translation(R, p),)
    return (R, p)


def make_spline(kind, knots, order=4, dt=0.5, t0=0.2):
    return SPLINE_CLASSES[kind](*knots, order=order, dt=dt, t0=t0, trainable=False)


def spline_knots(spline, kind):
    """The knot tensors of a spline (cloned), in constructor order."""
    if kind == "so3xr3":
        return (spline.rotations.detach().clone(), spline.positions.detach().clone())
    return (spline.knots.detach().clone(),)


def perturb_knot(kind, knots, n, delta):
    """Knots with knot n moved on the LEFT by the tangent delta (D,):
    so3 / se3 / se2 / so2 Exp(δ) X_n; so3xr3 [p_n + δ[:3], Exp(δ[3:]) R_n]; rd p_n + δ."""
    out = [k.clone() for k in knots]
    if kind == "rd":
        out[0][n] = out[0][n] + delta
    elif kind in ("so3", "se3", "se2", "so2"):
        out[0][n] = getattr(ts, kind).exp(delta) @ out[0][n]
    else:
        out[0][n] = ts.so3.exp(delta[3:]) @ out[0][n]
        out[1][n] = out[1][n] + delta[:3]
    return tuple(out)


def perturb_all(kind, knots, delta):
    """Every knot moved on the left by its row of delta (N, D)."""
    if kind == "rd":
        return (knots[0] + delta,)
    if kind in ("so3", "se3", "se2", "so2"):
        return (getattr(ts, kind).exp(delta) @ knots[0],)
    return (ts.so3.exp(delta[:, 3:]) @ knots[0], knots[1] + delta[:, :3])


def interior_times(spline, count, generator, margin=0.1):
    """Times strictly inside segments (u ∈ [margin, 1 − margin]), sorted: the spline's jerk is
    discontinuous at knot times for order 4, so time finite differences must stay inside a segment."""
    segments = spline.num_knots - spline.order + 1
    i = torch.randint(0, segments, (count,), generator=generator)
    u = margin + (1 - 2 * margin) * torch.rand(count, generator=generator, dtype=F64)
    return (spline.t0 + (i + u) * spline.dt).sort().values


# ---- oracles for spline-derived quantities -------------------------------------------------------
def rotation_of(kind, value):
    if kind in ("so3", "so2"):
        return value
    return value[..., :2, :2] if kind == "se2" else value[..., :3, :3]


def angular_velocity(kind, out):
    if kind in ("so3", "so2"):
        return out.velocity
    return out.velocity[..., 2:] if kind == "se2" else out.velocity[..., 3:]


def position_of(kind, value):
    if kind == "rd":
        return value
    return value[..., :2, 2] if kind == "se2" else value[..., :3, 3]


def random_angles(count, generator, low=0.3, high=2.0):
    """Planar rotation angles (count, 1) with |θ| uniform in [low, high] rad, random signs."""
    sign = torch.where(torch.rand(count, 1, generator=generator, dtype=F64) < 0.5, -1.0, 1.0).to(F64)
    return sign * (low + (high - low) * torch.rand(count, 1, generator=generator, dtype=F64))


def world_acceleration(kind, out):
    """p̈ (world frame): the position spline's 2nd derivative (SO3xR3), or R (ω × v + v̇) (SE3, from
    ṗ = R v: p̈ = Ṙ v + R v̇ = R (ω^ v + v̇)); the SE3 formula is checked against finite
    differences of p(t) in test_residual_values.py."""
    if kind == "so3xr3":
        return out.acceleration[..., :3]
    R = out.value[..., :3, :3]
    v, w = out.velocity[..., :3], out.velocity[..., 3:]
    body = torch.linalg.cross(w, v) + out.acceleration[..., :3]
    return (R @ body.unsqueeze(-1)).squeeze(-1)


def specific_force(kind, out, gravity):
    """Rᵀ (p̈ + g): the accelerometer's noise- and bias-free reading."""
    R = rotation_of(kind, out.value)
    return (R.transpose(-1, -2) @ (world_acceleration(kind, out) + gravity).unsqueeze(-1)).squeeze(-1)


def random_rotvecs(count, generator, low=0.3, high=2.0):
    """Rotation vectors with angles uniform in [low, high] rad, random axes."""
    axis = torch.nn.functional.normalize(torch.randn(count, 3, generator=generator, dtype=F64), dim=-1)
    angle = low + (high - low) * torch.rand(count, 1, generator=generator, dtype=F64)
    return axis * angle


# ---- residuals with measurements that are far from the truth ---------------------------------------
def offset_measurement(name, kind, spline, t, generator):
    """Measurements at spline times t that differ from the truth by O(1) (rotations by 0.3–2 rad)."""
    M = len(t)
    out = spline.evaluate(t, derivatives=2)

    def noise(*shape, scale=1.0):
        return scale * torch.randn(*shape, generator=generator, dtype=F64)

    if name == "orientation":
        # Log(R R̃ᵀ) = r  ⇔  R̃ = Exp(−r) R.
        if kind in PLANAR:
            return ts.so2.exp(-random_angles(M, generator)) @ rotation_of(kind, out.value)
        return ts.so3.exp(-random_rotvecs(M, generator)) @ rotation_of(kind, out.value)
    if name == "position":
        p = position_of(kind, out.value)
        return p + noise(*p.shape)
    if name == "pose":
        if kind == "rd":
            return out.value + noise(*out.value.shape)
        if kind == "so2":
            return ts.so2.exp(-random_angles(M, generator)) @ out.value
        if kind == "se2":
            return ts.se2.exp(-torch.cat((noise(M, 2), random_angles(M, generator)), dim=-1)) @ out.value
        if kind == "so3":
            return ts.so3.exp(-random_rotvecs(M, generator)) @ out.value
        xi = torch.cat((noise(M, 3), random_rotvecs(M, generator)), dim=-1)
        if kind == "se3":
            return ts.se3.exp(-xi) @ out.value
        R = ts.so3.exp(-xi[:, 3:]) @ out.value[..., :3, :3]
        return ts.se3.from_rotation_translation(R, out.value[..., :3, 3] + xi[:, :3])
    if name == "velocity":
        return out.velocity + noise(*out.velocity.shape)
    if name == "acceleration":
        return out.acceleration + noise(*out.acceleration.shape)
    if name == "gyroscope":
        w = angular_velocity(kind, out)
        return w + noise(*w.shape)
    if name == "accelerometer":
        return specific_force(kind, out, GRAVITY) + noise(M, 3)
    raise KeyError(name)


def make_residual(name, kind, spline, generator, count=12, time_offset=None, tau=0.0, information=None, margin=0.1):
    """A residual block of type ``name`` with count measurements inside segments and offset
    measurements; its parameters (biases, gravity, τ) get non-trivial values. Returns (residual, params)."""
    t_spline = interior_times(spline, count, generator, margin)
    measured = offset_measurement(name, kind, spline, t_spline, generator)
    stamps = t_spline - tau  # a measurement stamped t is compared with the spline at t + τ
    kwargs = {"information": information, "time_offset": time_offset}
    params = {}
    if time_offset:
        params[time_offset] = torch.tensor([tau], dtype=F64)
    if name == "gyroscope":
        kwargs["bias"] = "b_g"
        params["b_g"] = torch.tensor([0.03] if kind in PLANAR else [0.03, -0.02, 0.05], dtype=F64)
    if name == "accelerometer":
        kwargs["bias"], kwargs["gravity"] = "b_a", "gravity"
        params["b_a"] = torch.tensor([0.3, -0.2, 0.1], dtype=F64)
        params["gravity"] = GRAVITY.clone()
    return RESIDUAL_CLASSES[name](stamps, measured, **kwargs), params


# ---- finite differences ---------------------------------------------------------------------------
def fd_knot_jacobian(residual, kind, knots, spline_kwargs, params, h=1e-6):
    """Central differences of residual.residuals w.r.t. left perturbations of every knot:
    (M, m, N, D), column (n, i) for knot n, tangent direction i.

    All 2·N·D perturbed knot sets are stacked into one batched spline (constructing a spline runs
    its validation, ~20 ms; the residuals broadcast over the spline's batch dimension); two of them
    are cross-checked against unbatched splines built with :func:`perturb_knot`.
    """
    N = knots[0].shape[0]
    D = knots[0].shape[-1] if kind == "rd" else TANGENT[kind]
    eye = torch.eye(N * D, dtype=F64).reshape(N * D, N, D) * h
    delta = torch.cat((eye, -eye))  # (2ND, N, D): +h then −h, column (n, i) at n·D + i
    if kind == "so3xr3":
        stacked = (ts.so3.exp(delta[..., 3:]) @ knots[0], knots[1] + delta[..., :3])
    else:
        stacked = perturb_all(kind, tuple(k.expand(2 * N * D, *k.shape) for k in knots), delta)
    r = residual.residuals(make_spline(kind, stacked, **spline_kwargs), params)  # (2ND, M, m)
    assert r.shape[0] == 2 * N * D
    # Cross-check the stacking on two columns, rebuilt the slow way (one knot moved, unbatched spline).
    i0 = min(1, D - 1)  # SO2: D = 1
    for probe, n, i, sign in ((N * D + i0, 0, i0, -1.0), (N * D - 1, N - 1, D - 1, 1.0)):
        e = torch.zeros(D, dtype=F64)
        e[i] = sign * h
        single = residual.residuals(make_spline(kind, perturb_knot(kind, knots, n, e), **spline_kwargs), params)
        assert torch.allclose(r[probe], single, atol=1e-12, rtol=0)
    fd = (r[: N * D] - r[N * D :]) / (2 * h)  # (ND, M, m)
    M, m = fd.shape[1:]
    return fd.permute(1, 2, 0).reshape(M, m, N, D)


def fd_parameter_jacobian(residual, spline, params, name, h=1e-6):
    """Central differences of residual.residuals w.r.t. params[name]: (M, m, E)."""
    columns = []
    for i in range(params[name].numel()):
        cols = []
        for sign in (1.0, -1.0):
            p = {k: v.clone() for k, v in params.items()}
            p[name][i] += sign * h
            cols.append(residual.residuals(spline, p))
        columns.append((cols[0] - cols[1]) / (2 * h))
    return torch.stack(columns, dim=-1)


def dense_knot_jacobian(lin, num_knots):
    """The (M, m, N, D) Jacobian scattered from the Linearization's (M, k, m, D) blocks."""
    M, k, m, D = lin.knot_jacobian.shape
    J = torch.zeros(M, m, num_knots, D, dtype=lin.knot_jacobian.dtype)
    for row in range(M):
        for j in range(k):
            J[row, :, int(lin.start_index[row]) + j, :] += lin.knot_jacobian[row, j]
    return J


# ---- synthetic IMU + pose problems ------------------------------------------------------------------
TRUTH = {
    "b_g": torch.tensor([0.012, -0.021, 0.017], dtype=F64),
    "b_a": torch.tensor([0.11, -0.06, 0.08], dtype=F64),
    "gravity": GRAVITY.clone(),
    "tau": torch.tensor([0.004], dtype=F64),
}
INITIAL = {
    "b_g": torch.zeros(3, dtype=F64),
    "b_a": torch.zeros(3, dtype=F64),
    "gravity": torch.tensor([0.0, 0.0, 9.81], dtype=F64),
    "tau": torch.zeros(1, dtype=F64),
}


def truth_spline(kind, num_knots=16, order=4, dt=0.1, seed=3):
    """A ground-truth trajectory: rotations step ≈ 0.3 rad per knot, positions ≈ 0.15 m per knot."""
    return make_spline(kind, random_knots(kind, num_knots, seed, rot_step=0.3, pos_step=0.15), order=order, dt=dt, t0=0.0)


def synthetic_data(truth, kind, *, imu_rate=200.0, pose_rate=20.0, margin=0.02, sigma=None, seed=5, truth_params=TRUTH):
    """Gyroscope, accelerometer and pose measurements generated from the truth spline.

    IMU stamps t are in [t0 + margin, t_max − margin]; the reading stamped t is the truth at t + τ:
    ω̃ = ω(t + τ) + b_g, ã = R(t + τ)ᵀ (p̈(t + τ) + g) + b_a. Poses are stamped on the spline clock.
    sigma: None (noise-free) or a dict with "gyro", "accel", "pos", "rot" standard deviations.
    Returns a dict of tensors (times, measurements, and the noise added).
    """
    g = torch.Generator().manual_seed(seed)
    tau = float(truth_params["tau"])
    imu_t = torch.arange(truth.t0 + margin, truth.t_max - margin, 1.0 / imu_rate, dtype=F64)
    pose_t = torch.linspace(truth.t0, truth.t_max, int((truth.t_max - truth.t0) * pose_rate) + 1, dtype=F64)
    out = truth.evaluate(imu_t + tau, derivatives=2)
    gyro = angular_velocity(kind, out) + truth_params["b_g"]
    accel = specific_force(kind, out, truth_params["gravity"]) + truth_params["b_a"]
    pose = truth.evaluate(pose_t, derivatives=0).value
    if sigma is not None:
        gyro = gyro + sigma["gyro"] * torch.randn(gyro.shape, generator=g, dtype=F64)
        accel = accel + sigma["accel"] * torch.randn(accel.shape, generator=g, dtype=F64)
        # Noise chosen so that the pose residual is exactly the Gaussian draw ξ = [n_p, n_r]:
        # SO3xR3 r = [p − p̃, Log(R R̃ᵀ)] with p̃ = p − n_p, R̃ = Exp(−n_r) R; SE3 r = Log(T T̃⁻¹), T̃ = Exp(−ξ) T.
        xi = torch.cat(
            (
                sigma["pos"] * torch.randn(len(pose_t), 3, generator=g, dtype=F64),
                sigma["rot"] * torch.randn(len(pose_t), 3, generator=g, dtype=F64),
            ),
            dim=-1,
        )
        if kind == "se3":
            pose = ts.se3.exp(-xi) @ pose
        else:
            R = ts.so3.exp(-xi[:, 3:]) @ pose[..., :3, :3]
            pose = ts.se3.from_rotation_translation(R, pose[..., :3, 3] - xi[:, :3])
    return {"imu_t": imu_t, "gyro": gyro, "accel": accel, "pose_t": pose_t, "pose": pose}


def imu_pose_residuals(data, kind, sigma=None, gyro_loss=None):
    """Gyroscope (b_g, τ), accelerometer (b_a, gravity, τ) and pose residual blocks; with sigma,
    information = 1/σ² (pose: diag over [translation, rotation])."""
    gyro_info = accel_info = pose_info = None
    if sigma is not None:
        gyro_info, accel_info = 1.0 / sigma["gyro"] ** 2, 1.0 / sigma["accel"] ** 2
        pose_info = torch.tensor([1 / sigma["pos"] ** 2] * 3 + [1 / sigma["rot"] ** 2] * 3, dtype=F64)
    return [
        est.GyroscopeResidual(data["imu_t"], data["gyro"], bias="b_g", time_offset="tau", information=gyro_info, loss=gyro_loss),
        est.AccelerometerResidual(
            data["imu_t"], data["accel"], bias="b_a", gravity="gravity", time_offset="tau", information=accel_info
        ),
        est.PoseResidual(data["pose_t"], data["pose"], information=pose_info),
    ]


def perturbed_copy(truth, kind, seed=11, rot=0.05, pos=0.05):
    """A spline whose knots are the truth's moved by random left steps (the solver's initial guess)."""
    g = torch.Generator().manual_seed(seed)
    knots = spline_knots(truth, kind)
    N = truth.num_knots
    delta = torch.cat((pos * torch.randn(N, 3, generator=g, dtype=F64), rot * torch.randn(N, 3, generator=g, dtype=F64)), dim=-1)
    if kind == "so3":
        delta = delta[:, 3:]
    return SPLINE_CLASSES[kind](*perturb_all(kind, knots, delta), order=truth.order, dt=truth.dt, t0=truth.t0, trainable=False)


def knot_errors(estimate, truth, kind):
    """(max rotation angle error over knots, max position error over knots)."""
    if kind == "so3xr3":
        R_e, R_t = estimate.rotations, truth.rotations
        p_e, p_t = estimate.positions, truth.positions
    else:
        R_e, R_t = estimate.knots[..., :3, :3], truth.knots[..., :3, :3]
        p_e, p_t = estimate.knots[..., :3, 3], truth.knots[..., :3, 3]
    angle = ts.so3.log(R_e @ R_t.transpose(-1, -2)).norm(dim=-1).max()
    return float(angle), float((p_e - p_t).norm(dim=-1).max())
