"""The planar kinds against independent oracles built from other spline kinds:

- SO(2): the group is abelian, so the cumulative spline of rotations is the R¹ spline (RdSpline) of
  the unwrapped knot angles θ_n = θ_0 + Σ_{m≤n} Log(R_{m-1}ᵀ R_m): value Exp(θ(t)), velocity θ̇,
  acceleration θ̈, jerk θ⃛;
- SE(2): planar transforms embedded in SE(3) as rotations about z (4×4 rows [R, 0, p], [0, 0, 1, 0],
  [0, 0, 0, 1]) form a subgroup, and the SE(3) spline of the embedded knots stays in it: its value is the
  embedded SE(2) value, its body twist [v_x, v_y, 0, 0, 0, ω] is the SE(2) twist [v_x, v_y, ω]
  (acceleration and jerk alike), and its Jacobian blocks w.r.t. planar knot perturbations
  (rows and columns v_x, v_y, ω_z) are the SE(2) blocks; likewise SO(2) in SO(3);
- SE(2): Ṫ = T ξ^ with ξ = [v_x, v_y, ω], so ṗ = R v (central differences of the matrix).

The oracles use only ts.so2 / ts.se2 / ts.so3 / ts.se3 and the other spline classes.
"""

import pytest
import torch

import torchspline as ts

from ..conftest import ORDERS, interior_times, random_spline

F64 = torch.float64
NAMES = ("value", "velocity", "acceleration", "jerk")
PLANAR_ROWS = [0, 1, 5]  # v_x, v_y, ω_z of an SE(3) twist [v, ω]


def unwrapped_angles(R):
    """θ_n (…, N, 1) with Exp(θ_n) = R_n and θ_n − θ_{n−1} = Log(R_{n−1}ᵀ R_n) ∈ (−π, π]."""
    steps = ts.so2.log(R[..., :-1, :, :].transpose(-1, -2) @ R[..., 1:, :, :])
    start = ts.so2.log(R[..., :1, :, :])
    return torch.cat((start, start + steps.cumsum(-2)), dim=-2)


def embed_rotation(R):
    """(…, 2, 2) → (…, 3, 3): the rotation about z."""
    out = torch.zeros(*R.shape[:-2], 3, 3, dtype=R.dtype)
    out[..., :2, :2] = R
    out[..., 2, 2] = 1.0
    return out


def embed_transform(T):
    """(…, 3, 3) SE(2) → (…, 4, 4) SE(3): rotation about z, translation in the xy-plane."""
    R = embed_rotation(T[..., :2, :2])
    p = torch.cat((T[..., :2, 2], torch.zeros_like(T[..., :1, 2])), dim=-1)
    return ts.se3.from_rotation_translation(R, p)


def relative(a, b):
    """max |a − b| / (1 + max |b|)."""
    return float((a - b).abs().max() / (1 + b.abs().max()))


@pytest.mark.parametrize("k", ORDERS)
@pytest.mark.parametrize("step", [0.6, 3.0])
def test_so2_spline_is_the_r1_spline_of_the_unwrapped_angles(k, step):
    """step = 3.0: relative rotations up to ~π (and beyond, which the knot differences wrap)."""
    spline = random_spline("so2", order=k, num_knots=k + 4, batch=(2,), seed=k, step=step)
    theta = ts.RdSpline(unwrapped_angles(spline.knots), order=k, dt=spline.dt, t0=spline.t0, trainable=False)
    t = torch.linspace(spline.t0, spline.t_max, 61, dtype=F64)
    for method in ("recursive", "product"):
        out = spline.evaluate(t, 3, method=method)
        ref = theta.evaluate(t, 3)
        errors = {"value": relative(out.value, ts.so2.exp(ref.value))}
        errors |= {name: relative(getattr(out, name), getattr(ref, name)) for name in NAMES[1:]}
        assert max(errors.values()) < 1e-11, (method, errors)


@pytest.mark.parametrize("k", ORDERS)
@pytest.mark.parametrize("step", [0.6, 3.0])
@pytest.mark.parametrize("kind", ["se2", "so2"])
def test_planar_spline_is_the_3d_spline_of_the_embedded_knots(kind, k, step):
    """SE(2) in SE(3) and SO(2) in SO(3) as rotations about z: value, velocity, acceleration, jerk.

    step = 3.0 gives relative angles up to ~π and beyond (both Logs then wrap to the same −(2π − θ));
    the seeds keep every step > 1e-3 from π, where the SO(3) Log's axis sign is a rounding choice."""
    spline = random_spline(kind, order=k, num_knots=k + 4, batch=(2,), seed=40 + k, step=step)
    R = spline.knots[..., :2, :2]
    angles = ts.so2.log(R[..., :-1, :, :].transpose(-1, -2) @ R[..., 1:, :, :])
    assert float((angles.abs() - torch.pi).abs().min()) > 1e-3
    embed = embed_transform if kind == "se2" else embed_rotation
    cls = ts.SE3Spline if kind == "se2" else ts.SO3Spline
    spatial = cls(embed(spline.knots), order=k, dt=spline.dt, t0=spline.t0, trainable=False)
    rows = PLANAR_ROWS if kind == "se2" else [2]
    t = torch.linspace(spline.t0, spline.t_max, 61, dtype=F64)
    out, ref = spline.evaluate(t, 3), spatial.evaluate(t, 3)
    errors = {"value": relative(embed(out.value), ref.value)}
    for name in NAMES[1:]:
        x = getattr(ref, name)
        errors[name] = relative(getattr(out, name), x[..., rows])
        others = [i for i in range(x.shape[-1]) if i not in rows]
        errors[f"{name} out of plane"] = float(x[..., others].abs().max())
    assert max(errors.values()) < 1e-10, errors


@pytest.mark.parametrize("k", [2, 4, 5])
@pytest.mark.parametrize("kind", ["se2", "so2"])
def test_planar_jacobian_blocks_are_the_3d_blocks_of_planar_perturbations(kind, k):
    """Left knot perturbations in the plane: the SE(2) (SO(2)) blocks are the SE(3) (SO(3)) blocks of
    the embedded spline restricted to the planar rows and columns."""
    spline = random_spline(kind, order=k, num_knots=k + 3, batch=(2,), seed=50 + k)
    embed = embed_transform if kind == "se2" else embed_rotation
    cls = ts.SE3Spline if kind == "se2" else ts.SO3Spline
    spatial = cls(embed(spline.knots), order=k, dt=spline.dt, t0=spline.t0, trainable=False)
    rows = PLANAR_ROWS if kind == "se2" else [2]
    t = interior_times(spline, 9, torch.Generator().manual_seed(k))
    J, J3 = spline.jacobians(t, 2), spatial.jacobians(t, 2)
    assert torch.equal(J.start_index, J3.start_index)
    for name in ("value", "velocity", "acceleration"):
        planar = getattr(J3, name)[..., rows, :][..., rows]
        assert relative(getattr(J, name), planar) < 1e-11, name


def test_se2_velocity_is_the_body_twist(generator):
    """Ṫ = T ξ^ with ξ = [v_x, v_y, ω] (central differences of the matrix), so ṗ = R v."""
    spline = random_spline("se2", seed=70)
    t = interior_times(spline, 10, generator)
    h = 1e-6
    out = spline.evaluate(t, derivatives=1)
    T_dot = (spline.evaluate(t + h, 0).value - spline.evaluate(t - h, 0).value) / (2 * h)
    assert torch.allclose(out.value @ ts.se2.hat(out.velocity), T_dot, atol=1e-7)
    R = out.value[..., :2, :2]
    assert torch.allclose((R @ out.velocity[..., :2, None])[..., 0], T_dot[..., :2, 2], atol=1e-7)
